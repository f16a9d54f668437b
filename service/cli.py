"""The `safety-estimator` console script: the trainer's commands plus `serve`.

It lives here because `serve` needs the service and trainer/ never imports
service/; every other command line goes to `trainer.cli.main` unchanged.
"""

from __future__ import annotations

import sys

from service.sigterm import ctrl_c_said, hold_ctrl_c, stop_on_sigterm

stop_on_sigterm()  # before the imports below (seconds): a container's PID 1 drops SIGTERM
hold_ctrl_c()  # until the rule that says it is loaded

with ctrl_c_said():  # a Ctrl-C in the imports is said as the commands say one once they run
    from trainer.cli import main as trainer_main


def cmd_serve(argv: list[str]) -> int:
    # Imported on use: `train` and friends should not pay for uvicorn and FastAPI.
    from service.main import serve

    serve(argv)
    return 0


def main(argv: list[str] | None = None) -> int:
    return trainer_main(list(sys.argv[1:] if argv is None else argv),
                        extra={"serve": ("run the HTTP service", cmd_serve)})


if __name__ == "__main__":
    raise SystemExit(main())
