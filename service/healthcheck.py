"""A readiness probe for the container: `python -m service.healthcheck`, exit 0 when ready.

It asks `/health/ready` where the service listens by the same settings the service reads
(`SAFETY_ESTIMATOR_HOST`, `SAFETY_ESTIMATOR_PORT`), so `docker run -e` moving the interface
or the port moves the probe too: a wildcard interface (0.0.0.0, ::) is asked on its
loopback, any other on its own address. `PORT=0` (any free port) has no fixed port to ask,
and is refused with the reason. Exit 1 with one line on stderr when not ready.
"""

from __future__ import annotations

import os
import sys
import urllib.error
import urllib.request

from service import DEFAULT_HOST, DEFAULT_PORT, ENV_PREFIX, env_name

WILDCARDS = {"0.0.0.0": "127.0.0.1", "::": "::1", "[::]": "::1"}
"""Interfaces that bind every address, and the loopback address a probe asks them on."""
TIMEOUT_S = 2.0


def _setting(environ: dict[str, str], name: str, default: object) -> str:
    """A setting's variable as the service reads it (pydantic-settings: names of any case)."""
    wanted = env_name(ENV_PREFIX + name)
    found = [v for k, v in environ.items() if env_name(k) == wanted]
    return (found[-1] if found else str(default)).strip()


def probe_url(environ: dict[str, str]) -> str:
    """Where the readiness route of a service started with `environ` answers; ValueError
    where no fixed address can be said."""
    host = _setting(environ, "HOST", DEFAULT_HOST)
    host = WILDCARDS.get(host, host).strip("[]")
    port = _setting(environ, "PORT", DEFAULT_PORT)
    number = _port_number(port)
    if number is None or not 0 < number <= 65535:
        raise ValueError(f"{ENV_PREFIX}PORT={port!r}: a probe needs a fixed port in 1..65535 "
                         "(0 is any free port, which only the service knows)")
    return f"http://{f'[{host}]' if ':' in host else host}:{number}/health/ready"


def _port_number(text: str) -> int | None:
    """The port as the service's settings read the variable (pydantic's int from a string:
    `+8000`, `8_000` and `8000.0` are 8000), None where they refuse it. Before, only digits
    were taken: a service listening on such a spelling read as unhealthy for good."""
    from pydantic import TypeAdapter, ValidationError  # here: the probe imports no torch

    try:
        return TypeAdapter(int).validate_python(text)
    except ValidationError:
        return None


def main(environ: dict[str, str] | None = None) -> int:
    try:
        url = probe_url(dict(os.environ) if environ is None else environ)
    except ValueError as e:
        print(f"not ready: {e}", file=sys.stderr)
        return 1
    # No proxy: an HTTP_PROXY in the container's environment must not carry a loopback probe.
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    try:
        with opener.open(url, timeout=TIMEOUT_S) as answer:
            answer.read()
    except urllib.error.HTTPError as e:  # 503: the body says why
        print(f"not ready ({url}): {e.code} {e.read()[:500].decode(errors='replace')}",
              file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:  # refused, timed out, no such address
        print(f"not ready ({url}): {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
