"""The wire protocol: every message model and the msgpack codec (the keys they travel on: ``dnpg.wire.routes``).

Every message carries protocol version, kind, run id, sender, round, step and sequence number. Tensors travel as
raw little-endian bytes inside the msgpack map. Anything malformed raises ProtocolError with a short reason that
the receiving shell hands to its core as a ``Malformed`` event; it never reaches a core as a message.

Every kind is a strict pydantic model, except on the hot path: a W message (T_c per neighbour and round) is a
plain slotted record, :class:`WMsg`, in a frame of its own (``dnpg.wire.wframe``), checked by hand by :func:`decode`
exactly as its schema :class:`WSchema` would (``tests/test_protocol.py`` and ``tests/test_fuzz.py`` hold the two to
the same verdicts).
"""
from __future__ import annotations

import math
from typing import Annotated, Literal, Union, get_args

import msgpack
import numpy as np
from xxhash import xxh3_128_hexdigest
from pydantic import BaseModel, ConfigDict, Field, StrictBytes, TypeAdapter, ValidationError, model_validator
from typing_extensions import NotRequired, TypedDict

from dnpg.wire.common import MAX_MESSAGE_BYTES, VERSION, ProtocolError
from dnpg.wire.wframe import W_MAGIC, Vector, WMsg, decode_frame, encode_frame, w_message  # noqa: F401 (pr.w_message)

DIGEST = r"^[0-9a-f]{64}$"
NUMERICS = r"^([0-9a-f]{16})?$"


# ---- tensors ----------------------------------------------------------------------------------
class Tensor(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)
    dtype: Literal["<f8", "<i8"]
    shape: list[Annotated[int, Field(ge=0)]]
    data: StrictBytes

    @model_validator(mode="after")
    def _check(self) -> "Tensor":
        if len(self.shape) > 4:
            raise ValueError("tensor rank > 4")
        if len(self.data) != math.prod(self.shape) * 8:
            raise ValueError(f"tensor data has {len(self.data)} bytes, shape {self.shape} needs {math.prod(self.shape) * 8}")
        if self.dtype == "<f8" and not np.isfinite(np.frombuffer(self.data, "<f8")).all():
            raise ValueError("non-finite value in tensor")
        return self

    @classmethod
    def of(cls, x) -> "Tensor":
        """From a numpy array (float64 or int64) or a torch tensor."""
        arr = x.detach().numpy() if hasattr(x, "detach") else np.asarray(x)
        dt = "<f8" if arr.dtype.kind == "f" else "<i8"
        arr = np.ascontiguousarray(arr, dtype=dt)
        return cls.model_construct(dtype=dt, shape=list(arr.shape), data=arr.tobytes())

    numpy = Vector.numpy  # the array (a copy), one definition for both kinds of tensor


# ---- messages ---------------------------------------------------------------------------------
class Header(BaseModel):
    # strict: no coercion ("3" or 3.0 is not a round, "x" is not bytes); floats must be finite
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)
    v: Literal[1] = VERSION
    run: str = Field(max_length=128)
    sender: str = Field(max_length=64)  # "agent/<i>", "env", "coord", "cli"
    round: int = Field(ge=0)
    step: int = Field(0, ge=0)
    seq: int = Field(0, ge=0)


class RoundStart(Header):
    """coordinator -> all: round k starts (final: no batch, only evaluate theta(K)); ``reported``: the agents whose
    Report(k-1) it took (their decisions up to round k-1 are recorded: dnpg.wire.decisions)."""
    kind: Literal["round"] = "round"
    live: list[int] = Field(max_length=4096)
    isolated: list[int] = Field([], max_length=4096)
    final: bool = False
    reported: list[int] = Field([], max_length=4096)
    again: bool = False  # re-requested (Resend, a restarted coordinator): ``live`` is the round's live set by now


class Stop(Header):
    kind: Literal["stop"] = "stop"
    reason: str = Field("", max_length=200)


class Live(Header):
    """coordinator -> all: the live set of round k changed mid-round (an agent's liveliness token is gone).
    Its dead agents' edges are dropped for the rest of the round (weight to both diagonals)."""
    kind: Literal["live"] = "live"
    live: list[Annotated[int, Field(ge=1)]] = Field(max_length=4096)


class Resend(Header):
    """coordinator -> all: round k stalled (a process restarted, the router came back): publish again
    everything you published for rounds >= k - 1 (of the W_i(t) stream, the last few steps: dnpg.net.node).
    Receivers drop what they already have."""
    kind: Literal["resend"] = "resend"


class Control(Header):
    """dnpg isolate / heal / stop -> coordinator: applied at the next round boundary."""
    kind: Literal["control"] = "control"
    action: Literal["isolate", "heal", "stop"]
    agents: list[Annotated[int, Field(ge=1)]] = Field(max_length=4096)
    first: int | None = Field(None, ge=0)  # isolate rounds [first, last); None: from the next round
    last: int | None = Field(None, ge=0)  # None: until healed
    request: str = Field(max_length=64)


class Ack(Header):
    """coordinator -> dnpg isolate / heal: the request was applied (or refused, with the reason)."""
    kind: Literal["ack"] = "ack"
    request: str = Field(max_length=64)
    ok: bool
    detail: str = Field("", max_length=400)
    first: int = 0  # the round the change takes effect


class Theta(Header):
    """agent i -> envserver: theta_i(k) and W_i at the start of round k."""
    kind: Literal["theta"] = "theta"
    theta: Tensor
    W: Tensor


class Batch(Header):
    """envserver -> agents: the round's critic transitions (z, z') and actor batch z_b (no rewards). States are the
    env's global state vectors, float64 (T, D) (the path network: the robots' node indices); actions int64 (T, N);
    ``done`` (T_c,) int64 1 where the episode ended with that transition (no bootstrap term); ``bm`` (|B|, N, A_max)
    int64 1 where agent j may take action a in state bs_b (its action mask)."""
    kind: Literal["batch"] = "batch"
    s: Tensor
    a: Tensor
    s2: Tensor
    a2: Tensor
    done: Tensor
    bs: Tensor
    ba: Tensor
    bm: Tensor


class Reward(Header):
    """envserver -> agent i only: r_i(z) for the round's T_c transitions."""
    kind: Literal["reward"] = "reward"
    agent: int = Field(ge=1)
    r: Tensor


class WSchema(Header):
    """agent i -> neighbours: W_i(t) of round k (step = t). The fields of :class:`WMsg`, for the message log's JSON
    schema; on the wire a W message is a frame (``dnpg.wire.wframe``), not msgpack."""
    kind: Literal["W"] = "W"
    W: Tensor


class Entry(TypedDict):
    """One decision timing made for an agent: out, stop, skip or resume (what each means: dnpg.wire.decisions)."""
    __pydantic_config__ = ConfigDict(extra="forbid", strict=True)  # type: ignore[misc]
    what: Literal["out", "stop", "skip", "resume"]
    round: Annotated[int, Field(ge=0)]
    step: NotRequired[Annotated[int, Field(ge=-1)]]
    agents: NotRequired[Annotated[list[Annotated[int, Field(ge=1)]], Field(max_length=4096)]]
    ckpt: NotRequired[Annotated[int, Field(ge=-1)]]
    until: NotRequired[Annotated[int, Field(ge=0)]]


DECISIONS_MAX = 4096  # entries per Decision or Report (an agent's unconfirmed ones: a few per fault)


class Decision(Header):
    """agent i -> coordinator: its decisions not yet confirmed (RoundStart.reported), sent when one is made."""
    kind: Literal["decision"] = "decision"
    entries: list[Entry] = Field(max_length=DECISIONS_MAX)


class Report(Header):
    """agent i -> coordinator: round k done."""
    kind: Literal["report"] = "report"
    td_error: float
    critic_s: float = Field(ge=0)  # from the critic's first step to its last (the caller's clock)
    steps_s: float = Field(0.0, ge=0)  # from the end of its step 0 to the end of its last: T_c - 1 steps, steady
    missed: int = Field(0, ge=0)
    W_mixed: int = Field(0, ge=0)  # neighbours' W_j(t) that entered a critic step so far
    resumed_from: int = Field(-1, ge=-1)  # first report after a restart: the checkpointed round
    rejected: dict[Annotated[str, Field(max_length=32)], Annotated[int, Field(ge=0)]] = Field({}, max_length=64)
    # messages this agent's shell rejected so far, by reason
    theta_digest: str = Field(pattern=DIGEST)
    W_digest: str = Field(pattern=DIGEST)
    numerics: str = Field("", pattern=NUMERICS)  # the sender's numerics fingerprint (dnpg.model.probe)
    decisions: list[Entry] = Field([], max_length=DECISIONS_MAX)  # its decisions not yet confirmed, this round's too


class Eval(Header):
    """envserver -> coordinator: J of theta(k) (round = k), its gradient norm, consensus error."""
    kind: Literal["eval"] = "eval"
    J: float | None = None  # None: not an evaluation round (train.eval_every)
    J_half_width: float = Field(0.0, ge=0)  # 95% half-width of a Monte Carlo J (0: exact)
    grad_norm: float | None = Field(None, ge=0)
    consensus_error: float = Field(ge=0)
    forward_prob: list[float] = Field([], max_length=4096)  # per agent, 1 - pi_i(stay | s_0)
    J_star: float | None = None  # Eval(0) of an enumerable world: the optimum (the coordinator's summary needs it)
    numerics: str = Field("", pattern=NUMERICS)  # the envserver's numerics fingerprint (dnpg.model.probe)
    # agent -> the round of the theta_i it used for round k when not theta_i(k) (a dead agent's last; -1: theta_i(0))
    stale: dict[Annotated[str, Field(max_length=8)], Annotated[int, Field(ge=-1)]] = Field({}, max_length=4096)


WLOG_MAX = 4096  # entries per WLog message (an agent sends one per round: T_c entries, or more often)
XXH3 = r"^[0-9a-f]{32}$"


def W_summary(data) -> tuple[float, str]:
    """How the message log identifies a per-step W_i(t): the L2 norm and the xxh3-128 (hex) of its float64 bytes
    (whoever logs it: the recorder off the wire, or its sender for a WLog)."""
    arr = np.frombuffer(data, "<f8")
    return math.sqrt(float(arr.dot(arr))), xxh3_128_hexdigest(data)


class WLog(Header):
    """agent i -> the message log: the W_i(t) messages it published since its last WLog, one entry per message
    (round, step, phase of its key, seq, wire size, the sender's wall clock at its put in ns, the L2 norm and
    xxh3-128 of its float64 bytes). With ``--record sample`` the recorder does not subscribe to the W stream (the
    bulk of the traffic); the sender logs it (dnpg.net.wlog.WLogTap) and the recorder writes each entry as that W
    message's record. Sent only while a subscriber matches its key."""
    kind: Literal["wlog"] = "wlog"
    shape: list[Annotated[int, Field(ge=0)]] = Field(max_length=4)
    rounds: list[Annotated[int, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    steps: list[Annotated[int, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    phases: list[Annotated[int, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    seqs: list[Annotated[int, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    wire_bytes: list[Annotated[int, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    pub_ns: list[Annotated[int, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    norms: list[Annotated[float, Field(ge=0)]] = Field(max_length=WLOG_MAX)
    digests: list[Annotated[str, Field(pattern=XXH3)]] = Field(max_length=WLOG_MAX)

    @model_validator(mode="after")
    def _columns(self) -> "WLog":
        n = len(self.rounds)
        if any(len(c) != n for c in (self.steps, self.phases, self.seqs, self.wire_bytes, self.pub_ns, self.norms,
                                     self.digests)):
            raise ValueError("wlog: columns of different lengths")
        return self


Message = Annotated[Union[RoundStart, Stop, Live, Resend, Control, Ack, Theta, Batch, Reward, WSchema, Report, Eval, WLog,
                          Decision],
                    Field(discriminator="kind")]
_ADAPTER: TypeAdapter = TypeAdapter(Message)
KINDS: dict[str, type[Header]] = {c.model_fields["kind"].default: c for c in get_args(get_args(Message)[0])}  # kind -> model


def _plain(msg: BaseModel) -> dict:
    """The field dict of a message, nested tensors as plain dicts (what model_dump gives, cheaper)."""
    return {k: (_plain(v) if isinstance(v, BaseModel) else v) for k, v in msg.__dict__.items()}


def encode(msg: Header | WMsg) -> bytes:
    if type(msg) is WMsg:
        if msg.frame is not None:
            return msg.frame
        return encode_frame(msg.run, msg.sender, msg.round, msg.step, msg.seq, msg.W.shape, msg.W.data, msg.W.dtype)
    return msgpack.packb(_plain(msg), use_bin_type=True)


def message_cap(problem) -> int:
    """The largest payload any message of this problem can need, with generous headroom: anything
    bigger is rejected (reason "size") before msgpack sees it."""
    sc, n, D, A = problem.scenario, problem.n, problem.world.state_dim, problem.world.a_max
    W = problem.init.W0_np.size
    batch = sc.critic.T_c * (2 * D + 2 * n + 1) + sc.actor.batch * (D + n + n * A)
    floats = max(W + W // n, batch, sc.critic.T_c, 3 * n)
    return 2 * 8 * floats + 64 * 1024


def decode(payload: bytes, max_bytes: int = MAX_MESSAGE_BYTES, finite_W: bool = True) -> Header | WMsg:
    """A checked message (its key is routes.check's business). ``finite_W=False``: a W frame's values are not
    checked here (a receiver whose range check rejects non-finite values anyway saves a pass over the data)."""
    if len(payload) > max_bytes:
        raise ProtocolError("size", f"{len(payload)} bytes")
    if payload[:2] == W_MAGIC:
        return decode_frame(payload, finite_W)
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types
        raise ProtocolError("msgpack", type(e).__name__) from None
    if not isinstance(data, dict):
        raise ProtocolError("schema", "not a map")
    v = data.get("v")
    if type(v) is not int or v != VERSION:  # True == 1 in Python: not a version
        raise ProtocolError("version", repr(v)[:20])
    if data.get("kind") == "W":
        raise ProtocolError("schema", "a W message travels as a W frame, not as msgpack")
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as e:
        err = e.errors()[0]
        reason = "nonfinite" if "non-finite" in err["msg"] or err["type"] == "finite_number" \
            else "shape" if "tensor" in err["msg"] else "schema"
        raise ProtocolError(reason, f"{'.'.join(map(str, err['loc']))}: {err['msg']}"[:200]) from None
