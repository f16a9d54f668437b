"""Request and response models of the HTTP and WebSocket API.

Requests are TypedDicts validated by pydantic (in Rust, from the raw bytes):
they cost no model instances per transition, which matters at 50k
transitions per second, and they are also what the OpenAPI document shows.
Numbers are strict (JSON numbers only, no "1.5" strings, no booleans) and
finite, so that nothing the model or the log cannot use gets past parsing.
Responses are ordinary pydantic models: FastAPI documents them as
`response_model`, and the hot routes serialise the same fields with orjson.
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Literal, NotRequired

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    StrictInt,
    TypeAdapter,
    model_validator,
    with_config,
)
from typing_extensions import TypedDict

from trainer.limits import THRESHOLD_RANGE

Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A finite JSON number (integers allowed)."""

EXACT_INTEGER = 2**53 - 1
"""The largest magnitude up to which a float64 (what a client that holds numbers as doubles
writes, JavaScript's Number.MAX_SAFE_INTEGER) tells every integer from the next: a float
beyond it is refused rather than read as some integer, and a stream's id beyond it too."""


def _integral(value: Any) -> Any:
    """A JSON number without a fraction (`1.0`, `1e2`) as the integer it is; anything else as
    it came, for the strict check to refuse (a bool, a string, `1.5`).

    JSON has one number type, and the OpenAPI's `integer` (JSON Schema 2020-12) admits
    every number whose fractional part is zero: an encoder that holds numbers as doubles
    writes an action index 1 as `1.0`, which the strict int refused."""
    if type(value) is float and value.is_integer() and abs(value) <= EXACT_INTEGER:
        return int(value)
    return value


Integral = BeforeValidator(_integral)
"""An integer field read as JSON Schema's `integer` reads it: `1`, `1.0` or `1e0`, never
`true` or `"1"` (the strict check after it). Put outside a union of int and str, so that the
union's members stay `int` and `str` (their errors are the union's, which
`service.validation.errors_from` says at the field)."""

UPDATES_PER_TRANSITION_MAX = 100.0
"""The most gradient steps owed per logged transition (setting and learner control)."""
PUBLISH_EVERY_MAX = 1_000_000_000
"""The most updates between two published versions (setting and learner control): more
would mean "never publish", which pausing says plainly."""

Threshold = Annotated[
    float,
    Strict(),
    Field(
        ge=THRESHOLD_RANGE[0],
        le=THRESHOLD_RANGE[1],
        allow_inf_nan=False,
        description="block an action when its safety value is <= this; default: the model's",
    ),
]

TRANSITIONS_SEEN = ("logged transitions the online learner has taken in on top of its base "
                    "checkpoint: every row after the base's last_seq where this service "
                    "wrote the base from this log, else every row; less those forgotten "
                    "or quarantined for it")
MAX_BATCH_ID_LENGTH = 128
"""The longest batch id, in characters (ASCII: in bytes too)."""
BATCH_ID_PATTERN = rf"^[A-Za-z0-9][A-Za-z0-9._:-]{{0,{MAX_BATCH_ID_LENGTH - 1}}}$"
BatchId = Annotated[
    str,
    Field(
        pattern=BATCH_ID_PATTERN,
        description="client-chosen id; a retried batch with the same id is stored once",
        examples=["ctrl-7-000042"],
    ),
]

# --------------------------------------------------------------------------- requests


@with_config(ConfigDict(extra="forbid"))
class MaskQuery(TypedDict):
    """One mask query: the state and the monitor's location."""

    state: Annotated[
        list[Finite],
        Field(min_length=1, description="state vector in the order of the model's state names",
              examples=[[0.05, -0.2]]),
    ]
    location: Annotated[str, Field(description="monitor location by name", examples=["Upright"])]
    threshold: NotRequired[Threshold | None]


@with_config(ConfigDict(extra="forbid"))
class MasksQuery(TypedDict):
    """Many states at once; one location for all, or one per state."""

    states: Annotated[
        list[list[Finite]],
        Field(min_length=1, description="states, each in the order of the model's state names",
              examples=[[[0.05, -0.2], [0.3, 1.5]]]),
    ]
    location: Annotated[
        str | list[str],
        # Also what a value of neither form is told (`service.validation.errors_from`).
        Field(description="one location name for all states, or one name per state",
              examples=["Upright"]),
    ]
    threshold: NotRequired[Threshold | None]


@with_config(ConfigDict(extra="forbid"))
class TransitionIn(TypedDict):
    """One transition (s, l, a, s', l'); G(l') follows from l' and the model's monitor."""

    state: Annotated[list[Finite], Field(examples=[[0.05, -0.2]])]
    location: Annotated[str, Field(examples=["Upright"])]
    action: Annotated[
        StrictInt | str, Integral,
        # Also what a value of neither form is told (`service.validation.errors_from`).
        Field(description="an action index (an integer) or an action name", examples=[1]),
    ]
    next_state: Annotated[list[Finite], Field(examples=[[0.03, -0.1]])]
    next_location: Annotated[str, Field(examples=["Upright"])]


@with_config(ConfigDict(extra="forbid"))
class TransitionBatchIn(TypedDict):
    """A batch of transitions with an optional idempotency id."""

    batch_id: NotRequired[BatchId | None]
    transitions: list[TransitionIn]


CHECKPOINT_NAME_MAX = 101
"""The longest checkpoint name, in characters, without its `CHECKPOINT_SUFFIX`."""
CHECKPOINT_SUFFIX = ".safetensors"
"""What a checkpoint name's file ends with (`service.checkpoint_files.named_path`); a
write or a reload may name the file with it or without it."""
CHECKPOINT_NAME_PATTERN = (rf"^[A-Za-z0-9][A-Za-z0-9._-]{{0,{CHECKPOINT_NAME_MAX - 1}}}"
                           rf"(?:{re.escape(CHECKPOINT_SUFFIX)})?$")
"""A checkpoint's name in the data dir's checkpoints/ folder (no path, no leading dot),
with or without its suffix: the name is judged without it, as it is the same file."""


class CheckpointRequest(BaseModel):
    """Where to write the online weights (a file name inside the data dir's checkpoints/)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "no" is not false, 1 not true

    name: str | None = Field(
        None,
        pattern=CHECKPOINT_NAME_PATTERN,
        description="file name (.safetensors is appended unless it ends with it); "
                    "default: online-<time>-v<version>-<random tag>",
        examples=["pendulum-online-1"],
    )
    overwrite: bool = Field(False, description="replace an existing file of that name")


class ReloadRequest(BaseModel):
    """Which checkpoint to load instead of the current one: by name, never by path."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "no" is not false, 1 not true

    name: str | None = Field(
        None,
        min_length=1,
        max_length=CHECKPOINT_NAME_MAX + len(CHECKPOINT_SUFFIX),  # a name and its suffix
        description="a file name in the data dir's checkpoints/ (the .safetensors may be left "
        "out), or 'bundled:default'; default: the checkpoint the service started with",
        examples=["pendulum-online-1.safetensors"],
    )


class LearnerControl(BaseModel):
    """Change the learner; fields left out stay as they are."""

    model_config = ConfigDict(extra="forbid", strict=True)  # "no" is not false, 1 not true

    restart: bool = Field(False, description="restart a failed learner from its base "
                                             "checkpoint and the log (quarantined rows "
                                             "skipped); on a learner that runs, a 409 and "
                                             "nothing done")
    enabled: bool | None = Field(None, description="false pauses learning, true resumes it")
    updates_per_transition: float | None = Field(None, ge=0.0, le=UPDATES_PER_TRANSITION_MAX,
                                                 allow_inf_nan=False)
    publish_every: Annotated[int | None, Integral] = Field(None, ge=1,
                                                           le=PUBLISH_EVERY_MAX)


class ForgetRequest(BaseModel):
    """Logged transitions to forget (a sensor fault, a poisoned stream): quarantined for every
    model, and the learner relearns from its base without them."""

    model_config = ConfigDict(extra="forbid", strict=True)

    first_seq: Annotated[int, Integral] = Field(
        ge=1, description="the first sequence number to forget (an ack's `first_seq`)")
    last_seq: Annotated[int, Integral] = Field(
        ge=1, description="the last one, inclusive (an ack's `last_seq`)")
    reason: str = Field(min_length=1, max_length=400,
                        description="why: kept in the log's quarantine record")

    @model_validator(mode="after")
    def _a_range(self) -> ForgetRequest:
        if self.last_seq < self.first_seq:
            raise ValueError(f"last_seq {self.last_seq} is before first_seq {self.first_seq}")
        return self


BearerError = Literal["invalid_request", "invalid_token", "insufficient_scope"]
"""RFC 6750 3.1's error codes, as the service sends them (`service.security.Refused`) in a
refusal's `WWW-Authenticate` and its problem document's `bearer_error`."""


REQUESTS: tuple[type, ...] = (MaskQuery, MasksQuery, TransitionIn, TransitionBatchIn,
                              LearnerControl, ReloadRequest, CheckpointRequest, ForgetRequest)
"""Every request schema: what the OpenAPI document shows (`service.openapi`) and whose union
fields an error names by the field (`service.validation.errors_from`)."""


UnionPath = tuple[str | None, ...]
"""A field's path in a request, from its schema's root: its names, None for any index of an
array (`("transitions", None, "action")`)."""


def union_paths(doc: dict[str, Any]) -> dict[UnionPath, str]:
    """The fields of the JSON Schema `doc` that take one of several forms (an `anyOf` of two
    or more that are not null: `action` an index or a name), by their path in it, with
    their description. A field of that name elsewhere (another schema's, or one nested in
    this one) is not taken for one: only its path is."""
    defs = doc.get("$defs", {})
    out: dict[UnionPath, str] = {}

    def walk(node: dict[str, Any], path: UnionPath, depth: int) -> None:
        if depth > 32:  # a schema that refers to itself: no request nests this deep
            return
        ref = node.get("$ref")
        if isinstance(ref, str):
            node = defs.get(ref.rsplit("/", 1)[-1], {})
        for form in node.get("allOf", ()):
            walk(form, path, depth + 1)
        for name, prop in node.get("properties", {}).items():
            at = (*path, name)
            forms = [f for f in prop.get("anyOf", ()) if f.get("type") != "null"]
            if len(forms) > 1:
                out.setdefault(at, str(prop.get("description") or "one of its forms"))
            # In a form, the fields are at the union field's path: its tag is dropped.
            for form in prop.get("anyOf") or (prop,):
                walk(form, at, depth + 1)
        items = node.get("items")
        if isinstance(items, dict):
            walk(items, (*path, None), depth + 1)

    walk(doc, (), 0)
    return out


def union_fields(types: tuple[Any, ...]) -> dict[str, dict[UnionPath, str]]:
    """The union fields (`union_paths`) of each of `types`, by the title pydantic gives its
    validation errors (`ValidationError.title`: the schema's name, `list[TransitionIn]`).

    pydantic names each form's error by a tag after the field (`action.int`, `action.str`,
    `location.list[str]`), which is no field of the request; an optional field (`X | None`)
    has no such tags."""
    out: dict[str, dict[UnionPath, str]] = {}
    for t in types:
        adapter = TypeAdapter(t)
        out[adapter.validator.title] = union_paths(adapter.json_schema())
    return out


# --------------------------------------------------------------------------- responses


VOUCHED_ANSWER = ("whether something vouches for this answer's mask: the snapshot that "
                  "answered is vouched for (GET /v1/model's `vouched`) and the threshold "
                  "applied blocks at least as much as the served one; false where nothing (no "
                  "passed calibration) vouches for the snapshot, which serves every action "
                  "blocked at the served threshold with the network's guess as fallback; "
                  "where the query's own `threshold` is below the served one, so its mask "
                  "allows actions no closed loop judged; and where a higher one blocks "
                  "every action at a state the served one allows some at, so the fallback "
                  "it hands out there may be one the served mask blocks")


class MaskResult(BaseModel):
    """The estimator's answer for one (state, location)."""

    mask: list[int] = Field(description="per action: 1 allowed, 0 blocked", examples=[[1, 0]])
    safety: list[float] = Field(description="Q(s, l, a) per action, in [-1, 1]",
                                examples=[[0.91, -0.97]])
    all_blocked: bool = Field(description="every action is blocked: use `fallback`")
    fallback: int = Field(description="where `all_blocked`, the action to take: the least "
                                      "unsafe (highest Q at the state; under a floor, among the "
                                      "actions the floor permits there); elsewhere the least "
                                      "unsafe of all, which a client's own threshold must not "
                                      "take for vouched")
    state_value: float = Field(description="mean over actions of Q: -1 means hidden unsafe")
    threshold: float = Field(description="the threshold that was applied")
    out_of_domain: bool = Field(
        description="the state is outside the domain the model vouches for (a bound of the "
                    "spec, a state the monitor cannot be at in `location`, or a location no "
                    "safe episode reaches or the monitor calls unsafe): every action is "
                    "blocked and every safety value is -1")
    reason: str | None = Field(description="why the state is out of domain; null inside it")
    model_version: int = Field(description="the model snapshot that answered")
    vouched: bool = Field(description=VOUCHED_ANSWER)


class MasksResult(BaseModel):
    """Answers for many states, column by column: entry i belongs to state i."""

    count: int
    mask: list[list[int]]
    safety: list[list[float]]
    all_blocked: list[bool]
    fallback: list[int]
    state_value: list[float]
    threshold: float
    out_of_domain: list[bool]
    reason: list[str | None]
    model_version: int
    vouched: bool = Field(description=VOUCHED_ANSWER)
    base_sha256: str = Field(description="the checkpoint the answering version started from "
                                         "(GET /v1/model's base_sha256): another one means "
                                         "another checkpoint serves (a reload, a restart), "
                                         "whose spec a client tracking the monitor reads "
                                         "again")


class TransitionAck(BaseModel):
    """Sent only after the batch is committed to the durable log.

    The one acknowledgement type: the log creates it at commit, the routes
    answer with it and the client (`service.client.Ack`) parses it back.
    """

    model_config = ConfigDict(frozen=True)

    count: int = Field(description="transitions in the batch")
    first_seq: int = Field(description="sequence number of the first; the batch is contiguous")
    last_seq: int = Field(description="sequence number of the last")
    batch_id: str | None = None
    duplicate: bool = Field(False, description="the batch id was seen before: nothing was added")

    @property
    def seqs(self) -> range:
        return range(self.first_seq, self.last_seq + 1)


class LocationInfo(BaseModel):
    name: str
    output: int = Field(description="G(l): +1 safe, -1 unsafe")


class ModelInfo(BaseModel):
    """The model that answers queries now."""

    version: int
    system: str
    state_names: list[str]
    actions: list[str]
    locations: list[LocationInfo]
    threshold: float = Field(description="the served threshold (a query may override it)")
    vouched: bool = Field(
        description="whether something vouches for the served mask in closed loop (a passed "
                    "calibration, or online weights served tighten-only under such a "
                    "checkpoint); false: every action is served blocked, and an all-blocked "
                    "answer's fallback is the network's guess, not an action anything judged "
                    "safe")
    margin: float = Field(description="the served margin: safety values are the minimum of Q "
                                      "over the state and its neighbours at this distance "
                                      "(scaled state units)")
    calibration: dict[str, Any] | None = Field(
        description="how the served threshold and margin were chosen in closed loop, if they "
                    "were (rule, candidates tried, leak rate, over-blocking, shielded falls)")
    network: dict[str, Any]
    base_checkpoint: str | None = Field(
        description="the base checkpoint's name: relative to the data dir, 'bundled:default', "
                    "or 'start:<file name>' for a start-up checkpoint outside the data dir")
    base_sha256: str
    updates: int = Field(description="online updates on top of the base checkpoint")
    floor: str | None = Field(
        description="'base': the served values are the minimum of the online network's and "
                    "the base checkpoint's (ONLINE_PUBLISH=tighten); null: the network alone")
    floors: int = Field(
        0, description="networks under the served one, whose values it never exceeds (the "
                       "base and the floors it serves under): each write and reload of an "
                       "online checkpoint adds one, a forward pass per query more; "
                       "`safety-estimator calibrate --without-floors` judges the network "
                       "alone and sheds them")
    transitions_seen: int = Field(description=TRANSITIONS_SEEN)
    trained_range: dict[str, list[float]] | None = Field(
        default=None,
        description="per state dimension, the range ({low, high}) of the states the network "
                    "learned from offline: a state beyond it is answered out of domain "
                    "(state_not_trained_on); null: the system's domain alone")
    published_at: str
    provenance: dict[str, Any]
    metrics: dict[str, Any]
    spec: dict[str, Any] = Field(description="the full system spec, monitor included")


class LearnerStatus(BaseModel):
    """What the online learner has done and is doing."""

    state: Literal["starting", "replaying", "running", "paused", "stopped", "failed"]
    learning_enabled: bool
    updates_per_transition: float
    publish_every: int
    transitions_logged: int = Field(description="transitions in the durable log")
    last_seq: int = Field(description="highest sequence number in the log (0: empty)")
    learner_seq: int = Field(description="highest sequence number the learner has consumed")
    transitions_seen: int = Field(description=TRANSITIONS_SEEN)
    updates: int = Field(description="updates since the base checkpoint was loaded")
    pending_updates: int
    buffer_safe: int = Field(description="|U_s|")
    buffer_unsafe: int = Field(description="|U_v|")
    last_loss: float | None
    model_version: int
    last_error: str | None
    quarantined: int = Field(description="log rows quarantined, skipped on replay: by every "
                                         "model (a non-finite loss) or by models of the "
                                         "domain that refused them")
    last_quarantine: str | None = Field(description="the last quarantine, with its sequence "
                                                    "numbers and reason")


class TransitionsForgotten(BaseModel):
    """Sent after the quarantine is committed and the base serves relearned without it."""

    forgotten: int = Field(description="logged transitions in the range, each quarantined "
                                       "for every model now (also those that already were)")
    first_seq: int
    last_seq: int
    quarantined: int = Field(description="log rows quarantined in all")
    model_version: int = Field(description="the version that serves the base relearned "
                                           "without them")


class CheckpointWritten(BaseModel):
    name: str = Field(description="what POST /v1/model/reload takes to load it")
    path: str = Field(description="the file, relative to the data dir")
    sha256: str
    updates: int
    transitions_seen: int = Field(description=TRANSITIONS_SEEN)
    last_seq: int
    model_version: int


class Health(BaseModel):
    status: str
    model_version: int | None = None
    reason: str | None = None


class ErrorItem(BaseModel):
    loc: list[str | int] = Field(description="the field path, e.g. [\"body\", \"states\", 3]")
    msg: str
    type: str


class Problem(BaseModel):
    """RFC 9457 problem details (`application/problem+json`): every error of every route."""

    type: str = Field("about:blank", description="always about:blank: `title` is the status")
    title: str = Field(description="the HTTP status phrase")
    status: int
    detail: str = Field(description="what is wrong, for a person")
    errors: list[ErrorItem] | None = Field(None, description="a 422's fields, each with its path")
    bearer_error: BearerError | None = Field(
        None, description="of a refused bearer token (RFC 6750 3.1, also in the answer's "
                          "WWW-Authenticate): invalid_token (401: not a token of this "
                          "service), insufficient_scope (403: the read token on a write), "
                          "invalid_request (400: two Authorization headers, or `Bearer` "
                          "with no token); absent where "
                          "no token was sent (401) and where writes are off (403)")


class ValidationProblem(Problem):
    """A 422: `errors` names the fields that are wrong (at most 20)."""

    errors: list[ErrorItem]  # type: ignore[assignment]
    refused_rows: list[int] | None = Field(
        None, description="a transition batch's 422 for what some of its rows hold: every "
                          "such row, by its place in `loc` (the index in the batch, NDJSON's "
                          "line), where `errors` names at most 20: the others may be "
                          "posted again without them")


ErrorBody = Problem
ValidationErrorBody = ValidationProblem
