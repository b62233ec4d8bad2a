"""The wire contract: round trips of every message type and rejection of bad payloads."""

from __future__ import annotations

import dataclasses
import json
import math
import random
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.messages import (
    MESSAGE_TYPES,
    CameraCorner,
    Command,
    Message,
    MessageError,
    Reply,
    RobotCorrection,
    RobotState,
    ServoStatus,
    SimScene,
    SimTruth,
    TrainProgress,
    TrainResult,
    TrainSample,
    message_type_for_key,
)

NAN = float("nan")
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
maybe_nan = st.one_of(finite, st.just(NAN))
uint = st.integers(min_value=0, max_value=2**64 - 1)
text = st.text(max_size=40)


def vec(n: int, elem: st.SearchStrategy = finite) -> st.SearchStrategy:
    return st.lists(elem, min_size=n, max_size=n)


def _corner(valid: bool) -> st.SearchStrategy:
    xy = finite if valid else maybe_nan
    return st.builds(CameraCorner, camera=st.integers(1, 4), ipoc=uint, x=xy, y=xy,
                     valid=st.just(valid), quality=st.floats(0, 1), reason=text,
                     seq=uint, t_ns=uint)


STRATEGIES: dict[type[Message], st.SearchStrategy] = {
    RobotState: st.builds(RobotState, ipoc=uint, rist=vec(6), rsol=vec(6), delay=uint,
                          status=st.just("stopped"), stop_reason=text, seq=uint, t_ns=uint,
                          mode=st.sampled_from(["realtime", "lockstep"]), clamped=uint),
    RobotCorrection: st.builds(RobotCorrection, ipoc=uint, rkorr=vec(6), seq=uint, t_ns=uint),
    CameraCorner: st.one_of(_corner(True), _corner(False)),
    ServoStatus: st.builds(ServoStatus, ipoc=uint,
                           mode=st.sampled_from(["idle", "train", "servo", "hold", "stopped"]),
                           residual=st.one_of(st.floats(0, 1e6), st.just(NAN)),
                           counters=st.dictionaries(text, st.integers(0, 2**40), max_size=4),
                           detail=text, seq=uint, t_ns=uint),
    TrainSample: st.builds(TrainSample, dof=st.sampled_from(list("xyzabc")),
                           index=st.integers(-1000, 1000), r=finite, features=vec(8, maybe_nan),
                           ipoc=uint, seq=uint, t_ns=uint),
    SimTruth: st.builds(SimTruth, ipoc=uint, pose_error=vec(6), seq=uint, t_ns=uint),
    Command: st.builds(Command, command=st.text(min_size=1, max_size=20),
                       args=st.dictionaries(text, st.one_of(st.integers(-99, 99), text, finite),
                                            max_size=4), seq=uint, t_ns=uint),
    Reply: st.builds(Reply, ok=st.booleans(), message=text,
                     data=st.dictionaries(text, st.lists(finite, max_size=3), max_size=3),
                     seq=uint, t_ns=uint),
}


def _same(a: Message, b: Message) -> bool:
    """Field-wise equality where NaN equals NaN."""
    def norm(v):
        if isinstance(v, float) and math.isnan(v):
            return "NaN"
        if isinstance(v, tuple):
            return tuple(norm(x) for x in v)
        return v
    return type(a) is type(b) and {k: norm(v) for k, v in a.to_dict().items()} == \
        {k: norm(v) for k, v in b.to_dict().items()}


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None, derandomize=True)
@given(data=st.data())
def test_round_trip_keeps_every_field(cls, data):
    msg = data.draw(STRATEGIES[cls])
    back = cls.decode(msg.encode())
    assert _same(back, msg)
    assert back.encode() == msg.encode()


_EXAMPLES: dict[type[Message], Message] = {
    RobotState: RobotState(ipoc=7, rist=[1, 2, 3, 4, 5, 6], rsol=[1, 2, 3, 4, 5, 6], delay=0,
                           status="running", stop_reason=""),
    RobotCorrection: RobotCorrection(ipoc=7, rkorr=[0.1, 0, 0, 0, 0, -0.01]),
    CameraCorner: CameraCorner(camera=3, ipoc=7, x=320.5, y=240.25, valid=True, quality=0.9,
                               reason=""),
    ServoStatus: ServoStatus(ipoc=7, mode="servo", residual=1.5, counters={"late": 2}),
    TrainSample: TrainSample(dof="a", index=3, r=0.01, features=[NAN] * 8, ipoc=7),
    SimTruth: SimTruth(ipoc=7, pose_error=[0.1, 0.2, 0.3, 0.0, 0.0, 0.001]),
    SimScene: SimScene(scene=2, car_pose=[1500, 0, 800, 90, 0, 0], initial_error=[1, 2, 3, 0, 0,
                       0.01], disturb=True, seed=42),
    TrainProgress: TrainProgress(phase="move", progress=0.25, samples=10, detail="x 3/21"),
    TrainResult: TrainResult(ok=False, task="t", message="rank 5", samples=0, model_path="",
                             model_json=""),
    Command: Command(command="status"),
    Reply: Reply(ok=True, message="fine"),
}


def _wire(cls: type[Message], **changes) -> bytes:
    """The wire map of the example of ``cls`` with some fields changed or removed (None)."""
    obj = {k: list(v) if isinstance(v, tuple) else v
           for k, v in _EXAMPLES[cls].to_dict().items()}
    for k, v in changes.items():
        if v is None:
            obj.pop(k)
        else:
            obj[k] = v
    return msgpack.packb(obj)


ALL = list(_EXAMPLES)


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_example_round_trip(cls):
    msg = _EXAMPLES[cls].stamped(3, 1_700_000_000_000_000_000)
    assert _same(cls.decode(msg.encode()), msg)


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_random_bytes_are_rejected_with_message_error(cls):
    rng = random.Random(1234)
    for _ in range(300):
        junk = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
        with pytest.raises(MessageError):
            cls.decode(junk)


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_every_missing_required_field_is_named(cls):
    for name in cls.required_fields():
        with pytest.raises(MessageError, match=name):
            cls.decode(_wire(cls, **{name: None}))


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_non_map_and_oversized_payloads_are_rejected(cls):
    with pytest.raises(MessageError, match="map"):
        cls.decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(MessageError, match="exceeds"):
        cls.decode(b"\x00" * (cls.MAX_BYTES + 1))
    with pytest.raises(MessageError, match="bytes"):
        cls.decode("not bytes")


@pytest.mark.parametrize(("cls", "field", "value", "why"), [
    (RobotState, "ipoc", "7", "integer"),
    (RobotState, "ipoc", 7.0, "integer"),
    (RobotState, "ipoc", -1, r"\[0,"),
    (RobotState, "delay", True, "integer"),
    (RobotState, "rist", [0.0] * 5, "exactly 6"),
    (RobotState, "rsol", [0.0] * 7, "exactly 6"),
    (RobotState, "rist", [NAN] + [0.0] * 5, "NaN"),
    (RobotState, "rsol", [float("inf")] + [0.0] * 5, "finite"),
    (RobotState, "rist", "abcdef", "array"),
    (RobotState, "rist", ["1", 2, 3, 4, 5, 6], "number"),
    (RobotState, "status", "paused", "one of"),
    (RobotState, "mode", "fast", "one of"),
    (RobotState, "stop_reason", "oops", "empty while status is running"),
    (RobotCorrection, "rkorr", [0.0, NAN, 0.0, 0.0, 0.0, 0.0], "NaN"),
    (RobotCorrection, "rkorr", {"x": 1}, "array"),
    (CameraCorner, "camera", 5, r"\[1, 4\]"),
    (CameraCorner, "camera", 0, r"\[1, 4\]"),
    (CameraCorner, "x", NAN, "valid corner must have finite"),
    (CameraCorner, "quality", 1.5, r"\[0.0, 1.0\]"),
    (CameraCorner, "quality", NAN, "NaN"),
    (CameraCorner, "valid", 1, "boolean"),
    (ServoStatus, "mode", "dance", "one of"),
    (ServoStatus, "residual", -1.0, "must be in"),
    (ServoStatus, "counters", {"late": 1.5}, "integer"),
    (ServoStatus, "counters", [1, 2], "map"),
    (TrainSample, "dof", "w", "one of"),
    (TrainSample, "features", [0.0] * 7, "exactly 8"),
    (TrainSample, "r", NAN, "NaN"),
    (SimTruth, "pose_error", [NAN] * 6, "NaN"),
    (Command, "command", "", "characters"),
    (Reply, "ok", "yes", "boolean"),
    (RobotState, "seq", -5, r"\[0,"),
    (RobotState, "t_ns", 1.5, "integer"),
])
def test_bad_field_is_rejected_naming_it(cls, field, value, why):
    with pytest.raises(MessageError, match=why) as err:
        cls.decode(_wire(cls, **{field: value}))
    assert field in str(err.value) or cls.__name__ in str(err.value)


def test_construction_validates_so_an_invalid_message_cannot_exist():
    with pytest.raises(MessageError, match="NaN"):
        RobotCorrection(ipoc=1, rkorr=[NAN] * 6)
    good = _EXAMPLES[RobotCorrection]
    with pytest.raises(MessageError, match="exactly 6"):
        dataclasses.replace(good, rkorr=(0.0,) * 3)


def test_nan_is_kept_where_allowed():
    corner = CameraCorner(camera=1, ipoc=2, x=NAN, y=NAN, valid=False, quality=0.0,
                          reason="no edges")
    back = CameraCorner.decode(corner.encode())
    assert math.isnan(back.x) and math.isnan(back.y) and not back.valid
    sample = TrainSample.decode(_EXAMPLES[TrainSample].encode())
    assert all(math.isnan(v) for v in sample.features)


def test_unknown_fields_are_ignored_for_forward_compatibility():
    msg = RobotCorrection.decode(_wire(RobotCorrection, extra_field="new in v2"))
    assert msg == _EXAMPLES[RobotCorrection]


def test_vectors_are_tuples_of_floats_and_messages_hashable():
    msg = RobotState(ipoc=1, rist=[1, 2, 3, 4, 5, 6], rsol=(0,) * 6, delay=0,
                     status="running", stop_reason="")
    assert msg.rist == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert all(type(v) is float for v in msg.rist)
    assert hash(msg) == hash(RobotState.decode(msg.encode()))


def test_stamped_sets_only_seq_and_t_ns():
    base = _EXAMPLES[SimTruth]
    sent = base.stamped(41, 123)
    assert (sent.seq, sent.t_ns) == (41, 123)
    assert dataclasses.replace(sent, seq=0, t_ns=0) == base
    with pytest.raises(MessageError):
        base.stamped(-1, 0)


def test_keys_and_registry():
    assert CameraCorner.key_for(camera=2) == "camera/2/corner"
    assert _EXAMPLES[CameraCorner].key() == "camera/3/corner"
    assert RobotState.key_for() == "robot/state"
    assert Command.key_for(target="servo") == "servo/command"
    assert message_type_for_key("camera/4/corner") is CameraCorner
    assert message_type_for_key("robot/correction") is RobotCorrection
    assert message_type_for_key("camera/4/preview") is None
    assert message_type_for_key("robot/state/extra") is None
    assert set(MESSAGE_TYPES) >= {"robot/state", "robot/correction", "camera/*/corner",
                                  "servo/status", "train/sample", "sim/truth"}
    assert set(MESSAGE_TYPES.values()) <= set(_EXAMPLES), "every type needs a tested example"
    with pytest.raises(ValueError, match="camera"):
        CameraCorner.key_for()


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_json_schema_describes_every_field_and_nan(cls):
    schema = cls.json_schema()
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    fields = {f.name for f in dataclasses.fields(cls)}
    assert set(schema["properties"]) == fields
    assert set(schema["required"]) <= fields and {"seq", "t_ns"} <= set(schema["required"])
    for name, prop in schema["properties"].items():
        nan_ok = "NaN" in prop["description"] and "missing" in prop["description"]
        spec = next(f for f in dataclasses.fields(cls) if f.name == name).metadata["spec"]
        assert nan_ok == getattr(spec, "allow_nan", False), name


def test_nan_allowed_exactly_where_the_protocol_says():
    allowed = {(cls.__name__, name)
               for cls in ALL for name, prop in cls.json_schema()["properties"].items()
               if "NaN (msgpack float)" in prop["description"]}
    assert allowed == {("CameraCorner", "x"), ("CameraCorner", "y"),
                       ("TrainSample", "features"), ("ServoStatus", "residual")}


# ---------------------------------------------------------------------------------------------
# docs/PROTOCOL.md holds a generated block (field tables + JSON schemas) kept in sync here.

PROTOCOL_MD = Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md"
_BEGIN, _END = "<!-- BEGIN generated schemas -->", "<!-- END generated schemas -->"


def _type_name(prop: dict) -> str:
    t = prop.get("type")
    if t == "array":
        item = prop["items"]["type"]
        return f"[{prop['minItems']}] of {'number or NaN' if 'null' in item else 'number'}"
    if isinstance(t, list):
        return "number or NaN"
    if "enum" in prop:
        return " \\| ".join(f'"{v}"' for v in prop["enum"])
    return t


def generated_schemas_markdown() -> str:
    """Field tables and JSON schemas of every message type, from ``json_schema()``."""
    parts = ["Generated from `common/messages.py` (`json_schema()`); do not edit by hand: "
             "run `python -m tests.test_messages` to refresh."]
    for cls in [*MESSAGE_TYPES.values(), Command, Reply]:
        schema = cls.json_schema()
        rows = [f"| `{name}` | {_type_name(p)} | {'yes' if name in schema['required'] else 'no'}"
                f" | {p['description']} |" for name, p in schema["properties"].items()]
        parts += [f"### {cls.__name__}: `ibvs/<cell>/{cls.KEY}`", "", schema["description"], "",
                  "| field | type | required | meaning |", "|---|---|---|---|", *rows, "",
                  "```json", json.dumps(schema, indent=2), "```"]
    return "\n\n".join(parts[:1]) + "\n\n" + "\n".join(parts[1:])


def _doc_block() -> str:
    return f"{_BEGIN}\n{generated_schemas_markdown()}\n{_END}"


def test_protocol_doc_holds_the_current_schemas():
    text = PROTOCOL_MD.read_text()
    assert _BEGIN in text and _END in text
    start, stop = text.index(_BEGIN), text.index(_END) + len(_END)
    assert text[start:stop] == _doc_block(), "run `python -m tests.test_messages`"


if __name__ == "__main__":
    text = PROTOCOL_MD.read_text()
    start, stop = text.index(_BEGIN), text.index(_END) + len(_END)
    PROTOCOL_MD.write_text(text[:start] + _doc_block() + text[stop:])
    print(f"updated {PROTOCOL_MD}")
