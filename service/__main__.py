"""`python -m service [--checkpoint PATH] [--host HOST] [--port PORT]`."""

from service.sigterm import ctrl_c_said, hold_ctrl_c, stop_on_sigterm
from service.threads import set_env_defaults

stop_on_sigterm()  # before the imports below (seconds): a container's PID 1 drops SIGTERM
hold_ctrl_c()  # until the rule that says it is loaded
set_env_defaults()  # before numpy and torch are imported by what follows

with ctrl_c_said():  # a Ctrl-C in the imports; `main` says one after them, until uvicorn's
    from service.main import main

main()
