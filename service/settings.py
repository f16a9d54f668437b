"""Every setting of the service, read from environment variables with one prefix.

`SAFETY_ESTIMATOR_PORT=9000`, `SAFETY_ESTIMATOR_WRITE_TOKEN=...` and so on;
`serve()` lets `--checkpoint`, `--host` and `--port` override the first three.
One flat model keeps the table in docs/SERVICE.md and the environment in a
container in one-to-one correspondence.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service import DEFAULT_HOST, DEFAULT_PORT, ENV_PREFIX, env_name, token_problem
from service.schemas import PUBLISH_EVERY_MAX, UPDATES_PER_TRANSITION_MAX
from trainer.online import DEFAULT_UPDATES_PER_TRANSITION, OnlineConfig

_ONLINE = OnlineConfig()
"""The online learner's defaults, which the learner_* settings default to."""

# The bounds below are what a start refuses beyond, each naming its setting; what was
# measured at and beyond them is in docs/SERVICE.md's settings table.
MAX_BODY_BYTES_MAX = 64 * 1024 * 1024
"""Largest MAX_BODY_BYTES: the start's write probe is a batch as large as one body carries
(`service.state.largest_batch`), its pages stay in the log's file, and uvicorn's WebSocket
frame cap is twice the setting."""
MAX_TRANSITIONS_PER_BATCH_MAX = 100_000
"""Most MAX_TRANSITIONS_PER_BATCH: the other bound on the start's write probe (and on one
batch's transaction, which holds the log's writer for its whole length)."""
LEARNER_BUFFER_MAX = 1_000_000
"""Largest LEARNER_BUFFER: each of U_s and U_v is allocated whole at the learner's start
(and replayed from the log, 2 * capacity rows); beyond what memory holds the service comes
up never ready."""
MAX_BATCH_MAX = 65_536
"""Most MAX_BATCH: one query's states are parsed into Python lists and pass the network
at once, and a body can carry millions. A vector env of more sub-envs sends several
requests (the client's shield splits them at its own MAX_STATES)."""
MAX_PENDING_UPDATES_MAX = 1_000_000
"""Most MAX_PENDING_UPDATES: the cap is there so a burst does not queue hours of work, and
a larger one would no longer be one."""
LEARNER_BATCH_MAX = 65_536
"""Largest LEARNER_BATCH: each update samples and trains on a minibatch this large, so its
cost and its allocation grow with it; one too large fails the learner at its first update."""
LEARNER_CHUNK_MAX = 256
"""Most LEARNER_CHUNK: commands (a checkpoint's export, a reload, a forget) wait for the
chunk the learner is paying, and a route gives up on them after LEARNER_TIMEOUT_S."""
LOG_CHECK_S_MIN = 10.0
"""Fewest seconds between two integrity checks of the log: each reads the whole file, so
checks close together run back to back, a core busy and the WAL growing under the reader."""

CORES = os.cpu_count() or 1
"""The machine's logical CPUs: the most compute threads a setting may ask for. More only
wait for each other, and a value with no bound had torch and OpenBLAS start threads until
the machine refused every new process."""


class Settings(BaseSettings):
    """Configuration of one service process (see docs/SERVICE.md for the table)."""

    # No value in an error's text: a refused token must not reach a log.
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True,
                                      hide_input_in_errors=True)

    # Where and what to serve
    checkpoint: Path | None = Field(
        None, description="checkpoint to serve; empty: the bundled default checkpoint"
    )
    host: str = Field(DEFAULT_HOST, description="interface to bind (0.0.0.0 in a container)")
    port: int = Field(DEFAULT_PORT, ge=0, le=65535, description="TCP port (0: any free port)")
    data_dir: Path = Field(
        Path("data"), description="durable state: transition log, written checkpoints"
    )

    # Security
    write_token: SecretStr | None = Field(
        None, description="bearer token for write routes; unset: write routes are refused"
    )
    read_token: SecretStr | None = Field(
        None, description="bearer token for read routes; unset: reads are open"
    )

    # Input limits
    max_batch: int = Field(4096, ge=1, le=MAX_BATCH_MAX,
                           description=f"most states in one POST /v1/masks (at most "
                                       f"{MAX_BATCH_MAX})")
    max_transitions_per_batch: int = Field(
        10_000, ge=1, le=MAX_TRANSITIONS_PER_BATCH_MAX,
        description=f"most transitions in one POST /v1/transitions (at most "
                    f"{MAX_TRANSITIONS_PER_BATCH_MAX})"
    )
    max_body_bytes: int = Field(
        4 * 1024 * 1024, ge=1024, le=MAX_BODY_BYTES_MAX,
        description=f"largest request body or WebSocket message (1024 to "
                    f"{MAX_BODY_BYTES_MAX}: 64 MiB)"
    )

    out_of_domain: Literal["answer", "reject"] = Field(
        "answer",
        description="a mask query for a state out of the model's domain: 'answer' all blocked "
                    "with out_of_domain true, or 'reject' it with a 422",
    )

    max_header_bytes: int = Field(
        32 * 1024, ge=1024, le=1024 * 1024,
        description="largest request line and headers together (1024 to 1 MiB): a "
                    "request whose head passes it is answered 431 and its connection "
                    "closed")
    header_timeout_s: float = Field(
        10.0, gt=0.0, le=600.0,
        description="a connection must send a request's complete headers within this many "
                    "seconds (from its first byte, or from connecting), else it is closed")
    body_timeout_s: float = Field(
        60.0, gt=0.0, le=3600.0,
        description="a request body must arrive whole within this many seconds (408)")
    shutdown_grace_s: float = Field(
        5.0, gt=0.0, le=600.0,
        description="a stop (SIGTERM) waits this many seconds for requests in flight, then "
                    "cancels them unanswered and closes the learner and the log: keep it "
                    "well within the runtime's own grace (docker stop kills 10 s after "
                    "SIGTERM; at 10 s one client half-way through a body had it killed "
                    "before the close ran)")
    max_checkpoint_bytes: int = Field(
        256 * 1024 * 1024, ge=1024,
        description="largest checkpoint file the service reads: the start checkpoint (a start "
                    "over it is refused) and each POST /v1/model/reload")
    reload_timeout_s: float = Field(
        30.0, gt=0.0, le=600.0, description="time limit on reading a checkpoint for a reload")
    accept_lost_log: str | None = Field(
        None,
        description="start although the transition log lost acknowledged rows: the lost log's "
                    "id, as the refusal names it (a new log continues its sequence numbers)")

    # Online learning
    learning_enabled: bool = Field(True, description="learn online from posted transitions")
    online_publish: Literal["tighten", "replace"] = Field(
        "tighten",
        description="tighten: a published online version serves the minimum of its safety "
                    "values and the base checkpoint's (when the base's calibration passed), so "
                    "online learning can block more but never allow what the calibrated base "
                    "blocks; replace: the online network alone, which nothing vouches for, so "
                    "it serves every action blocked (a query may pass its own threshold; "
                    "calibrate a written checkpoint to serve it)")
    updates_per_transition: float = Field(
        float(DEFAULT_UPDATES_PER_TRANSITION), ge=0.0, le=UPDATES_PER_TRANSITION_MAX,
        description="gradient steps owed per logged transition"
    )
    publish_every: int = Field(
        100, ge=1, le=PUBLISH_EVERY_MAX,
        description="publish a new model version every this many updates"
    )
    max_pending_updates: int = Field(
        10_000, ge=1, le=MAX_PENDING_UPDATES_MAX,
        description=f"cap on owed updates, so a burst does not queue hours of work (at most "
                    f"{MAX_PENDING_UPDATES_MAX})"
    )
    learner_buffer: int = Field(_ONLINE.buffer_capacity, ge=1, le=LEARNER_BUFFER_MAX,
                                description=f"capacity of U_s and of U_v each (at most "
                                            f"{LEARNER_BUFFER_MAX}; both are allocated "
                                            f"whole at the start)")
    learner_batch: int = Field(_ONLINE.batch_size, ge=2, le=LEARNER_BATCH_MAX,
                               description=f"minibatch size (half U_s, half U_v; at most "
                                           f"{LEARNER_BATCH_MAX})")
    learner_lr: float = Field(_ONLINE.lr, gt=0.0, le=1.0,
                              description="Adam learning rate of the learner (at most 1: "
                                          "Adam's step per weight is about this size)")
    learner_seed: int = Field(
        _ONLINE.seed, ge=0,
        # Its generators take no negative seed: -1 passed here, and the learner failed at
        # the start (the service up, not ready) instead of the start naming the setting.
        description="seed of the learner's minibatch draws (0 or more)")
    learner_chunk: int = Field(
        16, ge=1, le=LEARNER_CHUNK_MAX,
        description=f"updates between two looks at new transitions and commands (at most "
                    f"{LEARNER_CHUNK_MAX}: a command waits for the chunk)"
    )
    learner_nice: int = Field(
        10, ge=0, le=19,
        description="OS niceness of the learner thread (Linux): queries win the CPU from it",
    )
    replay_core_size: int = Field(
        10_000, ge=0,
        description="most transitions per buffer saved into a written checkpoint "
                    "(>= LEARNER_BUFFER: all of them)",
    )

    # Durability and threads
    log_synchronous: Literal["FULL", "NORMAL"] = Field(
        "FULL", description="SQLite synchronous mode of the log (FULL survives power loss)"
    )
    log_check_s: float = Field(
        300.0, ge=LOG_CHECK_S_MIN, le=86400.0,
        description="seconds between two integrity checks of the transition log's file "
                    "(SQLite quick_check, on a reader's connection; it reads the whole "
                    "file, so at least 10 s): a file damaged in place stops the writes, as a "
                    "deleted one does")
    compute_threads: int = Field(
        1, ge=1, le=CORES,
        description="BLAS and torch threads, at most the machine's logical CPUs; 1 leaves "
                    "the cores to requests"
    )
    gc_freeze: bool = Field(
        True, description="freeze the start-up heap out of the garbage collector (faster requests)"
    )

    # Logging
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "INFO", description="DEBUG, INFO, WARNING or ERROR"
    )
    log_json: bool = Field(False, description="one JSON object per log line")
    access_log: bool = Field(False, description="uvicorn's per-request access log")
    opentelemetry: bool = Field(
        False, description="FastAPI's own OpenTelemetry spans and metrics (FastAPI >= 0.168)"
    )

    @field_validator("checkpoint", mode="before")
    @classmethod
    def _empty_is_default(cls, v: object) -> object:
        # An empty variable (SAFETY_ESTIMATOR_CHECKPOINT=) means "the default", not "./".
        return None if v == "" else v

    @field_validator("data_dir", mode="before")
    @classmethod
    def _a_data_dir_is_named(cls, v: object) -> object:
        # An empty value reads as the working directory, where the log would then be
        # written beside whatever the service was started from.
        if isinstance(v, str) and not v.strip():
            raise ValueError("empty: name the folder of the transition log and written "
                             "checkpoints (default: data)")
        return v

    @field_validator("host")
    @classmethod
    def _an_interface_is_named(cls, v: str) -> str:
        # An empty host binds every interface (asyncio's passive bind): a variable left
        # empty by a template would open a loopback service to the network without a word.
        if not v.strip():
            raise ValueError("empty: name the interface to bind (127.0.0.1, the default: this "
                             "machine only; 0.0.0.0 or :: for every interface)")
        return v

    @field_validator("write_token", "read_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, v: object) -> object:
        # An empty token would accept "Authorization: Bearer " : treat it as unset.
        return None if v in ("", None) else v

    @field_validator("write_token", "read_token")
    @classmethod
    def _token_a_header_can_carry(cls, v: SecretStr | None) -> SecretStr | None:
        # One that could never match would shut the routes it guards while the service
        # said they were on.
        problem = None if v is None else token_problem(v.get_secret_value())
        if problem:
            raise ValueError(problem)
        return v

    @field_validator("read_token")
    @classmethod
    def _readers_cannot_write(cls, v: SecretStr | None, info: ValidationInfo
                              ) -> SecretStr | None:
        # The write token reads too, so a read token equal to it handed every reader the
        # writes (transitions, reloads, forgets) without a word.
        write = info.data.get("write_token")
        if v is not None and write is not None \
                and v.get_secret_value() == write.get_secret_value():
            raise ValueError("the read token is the write token: every client that may "
                             "read could also write (transitions, reloads, forgets); give "
                             "readers a token of their own")
        return v

    def resolved_checkpoint(self) -> Path:
        """The checkpoint to load: the named one, else the bundled default."""
        if self.checkpoint is not None:
            return self.checkpoint
        from trainer.checkpoint import default_checkpoint_path

        return default_checkpoint_path()

    @property
    def checkpoints_dir(self) -> Path:
        """Where POST /v1/checkpoints writes and where relative reload paths point."""
        return self.data_dir / "checkpoints"


def unknown_variables(environ: Mapping[str, str]) -> list[str]:
    """The variables of `environ` with the settings' prefix that name no setting (any case,
    as the settings are read), each with the setting it is closest to where one is close.

    pydantic-settings ignores them; the service refuses to start on them, since a
    misspelled `READ_TOKEN` would leave reads open while its operator thinks them closed."""
    known = {env_name(ENV_PREFIX + name) for name in Settings.model_fields}
    said = []
    for name in sorted(environ):
        matched = env_name(name)
        if matched.startswith(ENV_PREFIX) and matched not in known:
            near = difflib.get_close_matches(matched, known, n=1, cutoff=0.75)
            said.append(f"{name} (did you mean {near[0]}?)" if near else name)
    return said


def repeated_variables(environ: Mapping[str, str]) -> list[str]:
    """The settings that more than one variable of `environ` names (spellings that differ in
    case only), each as those variables' names, in order.

    pydantic-settings takes one of them, whichever the environment lists last, and says
    nothing: `SAFETY_ESTIMATOR_READ_TOKEN=...` beside an empty `safety_estimator_read_token`
    left reads open. The service refuses to start on them instead."""
    known = {env_name(ENV_PREFIX + name) for name in Settings.model_fields}
    spellings: dict[str, list[str]] = {}
    for name in sorted(environ):
        if env_name(name) in known:
            spellings.setdefault(env_name(name), []).append(name)
    return [" and ".join(names) for _, names in sorted(spellings.items()) if len(names) > 1]
