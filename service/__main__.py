"""`python -m service [--checkpoint PATH] [--host HOST] [--port PORT]`."""

from service.threads import set_env_defaults

set_env_defaults()  # before numpy and torch are imported by what follows

from service.main import serve  # noqa: E402

serve()
