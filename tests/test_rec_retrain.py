"""`ibvs retrain`: from a real cell's recording it reproduces the online model; from a bare
recording of `train/sample` messages (any cell, no schemas, NaN, outliers) it recovers J."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.writer import Writer

from common.jacobian import load_model
from common.messages import TrainSample
from common.pose import DOFS
from services.cellrun import CellRun, CellSpec
from services.cli import main

FAST = Path(__file__).parent / "data" / "cell-fast.toml"


# ----------------------------------------------------------------------------- helpers

def true_jacobian(seed: int = 7) -> np.ndarray:
    """A plausible 8x6 J: px/mm for x, y, z and px/rad for a, b, c."""
    rng = np.random.default_rng(seed)
    return np.hstack([rng.normal(0, 3, (8, 3)), rng.normal(0, 1500, (8, 3))])


def synthetic_samples(J: np.ndarray, frames: int = 3, seed: int = 1) -> list[TrainSample]:
    """Sweeps of +-5 mm / +-1 deg, ``frames`` per pose, noise 0.05 px, 5 % sparks, 3 % NaN."""
    rng = np.random.default_rng(seed)
    f0 = rng.uniform(200, 600, 8)
    out, ipoc = [], 0
    for j, dof in enumerate(DOFS):
        steps = np.arange(-5.0, 5.5, 1.0) if j < 3 else np.radians(np.arange(-1.0, 1.25, 0.5))
        for index, r in enumerate(steps):
            for _ in range(frames):
                f = f0 + J[:, j] * r + rng.normal(0, 0.05, 8)
                f[rng.random(8) < 0.05] += 30.0
                f[rng.random(8) < 0.03] = np.nan
                out.append(TrainSample(dof=dof, index=index, r=float(r), features=tuple(f),
                                       ipoc=ipoc, seq=len(out), t_ns=10**18 + ipoc * 12_000_000))
                ipoc += 1
    return out


def write_bare_recording(path: Path, samples: list[TrainSample], cell: str = "othercell",
                         extra: dict[str, list[bytes]] | None = None) -> None:
    """An MCAP file as another program would write it: no schema, no metadata."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel(f"ibvs/{cell}/train/sample", "msgpack", 0)
        for s in samples:
            w.add_message(ch, s.t_ns, s.encode(), s.t_ns, s.seq)
        for topic, payloads in (extra or {}).items():
            other = w.register_channel(topic, "msgpack", 0)
            for i, data in enumerate(payloads):
                w.add_message(other, 10**18 + i, data, 10**18 + i, i)
        w.finish()


def retrain(capsys, *args: str) -> tuple[int, str, str]:
    code = main(["retrain", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


# ----------------------------------------------------------------------------- the real cell

@pytest.fixture(scope="module")
def cell_recording(tmp_path_factory):
    work = tmp_path_factory.mktemp("cell")
    spec = CellSpec(lockstep=True, seed=3, config=FAST, record=work / "run.mcap",
                    model=work / "model.json")
    with CellRun(spec, work) as cell:
        result = cell.train()
    assert result.ok, result.message
    return spec.record, Path(result.model_path), result


@pytest.mark.integration
def test_retraining_reproduces_the_online_model(cell_recording, tmp_path, capsys):
    record, online_path, result = cell_recording
    out = tmp_path / "retrained.json"
    code, text, _ = retrain(capsys, record, "-o", out)
    assert code == 0
    online, again = load_model(online_path), load_model(out)
    for name in ("J", "intercept", "curvature", "sigma", "support", "accepted", "n_rejected"):
        np.testing.assert_array_equal(getattr(again, name), getattr(online, name), name)
    assert (again.method, again.degree, again.task) == (online.method, online.degree,
                                                        online.task)
    # f_d: the online servo pools its f_d frames (not train/sample messages) with the
    # samples at r = 0; from the samples alone it agrees to the extractor's noise
    assert np.max(np.abs(again.f_d - online.f_d)) < 0.5
    assert "difference from the model of train/result #1" in text
    assert "J, max |new - old| per DOF: x 0 px/mm (0 %)" in text
    assert "acceptance: unchanged" in text and "verdict: usable" in text
    assert again.recording == record.name and again.training["samples"] == result.samples


@pytest.mark.integration
def test_retrain_with_another_estimator_reports_the_difference(cell_recording, tmp_path,
                                                               capsys):
    record, online_path, _ = cell_recording
    out = tmp_path / "ls.json"
    code, text, _ = retrain(capsys, record, "-o", out, "--estimator", "gm-paper",
                            "--degree", "1", "--sigma", "4", "--task", "other")
    if code != 0:  # the paper's line may be refused on curved sweeps: then no file at all
        assert not out.exists()
        return
    model, online = load_model(out), load_model(online_path)
    assert (model.method, model.degree, model.task) == ("gm-paper", 1, "other")
    assert np.all(model.sigma == 4.0) and model.sigma_source == "given"
    assert not np.array_equal(model.J, online.J)
    assert "method: gm -> gm-paper" in text and "degree: 2 -> 1" in text


# ----------------------------------------------------------------------------- bare recordings

def test_retrain_from_a_bare_recording_of_train_samples(tmp_path, capsys):
    J = true_jacobian()
    rec, out = tmp_path / "bare.mcap", tmp_path / "m.json"
    write_bare_recording(rec, synthetic_samples(J))
    code, text, _ = retrain(capsys, rec, "-o", out, "--task", "roof")
    assert code == 0, text
    model = load_model(out)
    rel = np.max(np.abs(model.J - J), axis=0) / np.max(np.abs(J), axis=0)
    assert np.all(rel < 0.01), rel
    assert model.task == "roof" and model.accepted.all()
    assert np.all(model.n_rejected.sum(axis=0) > 0)  # the sparks were seen as outliers
    assert "carries no model of this run" in text
    assert json.loads(out.read_text())["format"] == "ibvs-jacobian/1"


def test_retrain_picks_a_run_and_a_cell(tmp_path, capsys):
    J = true_jacobian()
    rec = tmp_path / "two-cells.mcap"
    other = [s.encode() for s in synthetic_samples(2 * J, seed=2)]
    write_bare_recording(rec, synthetic_samples(J), cell="a",
                         extra={"ibvs/b/train/sample": other})
    code, _, err = retrain(capsys, rec, "-o", tmp_path / "x.json")
    assert code == 2 and "--cell" in err and not (tmp_path / "x.json").exists()
    code, _, _ = retrain(capsys, rec, "-o", tmp_path / "b.json", "--cell", "b")
    assert code == 0
    np.testing.assert_allclose(load_model(tmp_path / "b.json").J, 2 * J, rtol=0.02, atol=0.05)


def test_rejected_or_incomplete_training_writes_nothing(tmp_path, capsys):
    J = true_jacobian()
    rec, out = tmp_path / "no-c.mcap", tmp_path / "m.json"
    write_bare_recording(rec, [s for s in synthetic_samples(J) if s.dof != "c"])
    code, _, err = retrain(capsys, rec, "-o", out)
    assert code == 2 and "missing ['c']" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    lost = [TrainSample(**{**s.to_dict(), "features": (np.nan, *s.features[1:])})
            if s.dof == "b" else s for s in synthetic_samples(J)]  # x1 never seen along b
    write_bare_recording(rec, lost)
    code, text, err = retrain(capsys, rec, "-o", out)
    assert code == 2 and "rejected" in err and "no model file written" in err
    assert "verdict: REJECTED" in text and not out.exists()
    assert not list(tmp_path.glob(".m.json.tmp*"))


def test_undecodable_samples_are_skipped_and_counted(tmp_path, capsys):
    samples = synthetic_samples(true_jacobian())
    rec, out = tmp_path / "junk.mcap", tmp_path / "m.json"
    junk = {"ibvs/othercell/train/sample": [b"\xc1 not msgpack",
                                            msgpack.packb({"seq": 1, "dof": "q"})]}
    write_bare_recording(rec, samples, extra=junk)
    code, text, err = retrain(capsys, rec, "-o", out)
    assert code == 0 and "2 did not decode and were skipped" in text and "warning" in err
    assert f"{len(samples)} samples" in text
