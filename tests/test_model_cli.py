"""The model commands as a user runs them: train → export → infer/evaluate, and one-line errors."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

from animaface.controller.errors import AnimafaceError  # noqa: E402
from animaface.controller.model.cli import evaluate_cmd, export_cmd, infer_cmd, train_cmd  # noqa: E402


def model_cmd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "animaface.sim", *args], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_train_export_infer_evaluate(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("model: {arch: streaming, streaming: {channels: 16, hidden: 16, dilations: [1, 2]}}\n"
                   "train: {batch_size: 4, crop_frames: 100, threads: 1, batches_per_epoch: 3}\n")
    run = tmp_path / "run"
    res = model_cmd("train", "--config", str(cfg), "--data", "synthetic:10", "--data", "synthetic:5", "--out", str(run),
                    "--epochs", "2")
    assert res.returncode == 0, res.stderr
    assert "best validation loss" in res.stderr and (run / "best.pt").is_file()
    info = json.loads((run / "run.json").read_text())
    assert info["train_utterances"] + info["val_utterances"] == 15  # both --data sources
    with pytest.raises(AnimafaceError, match="pass --resume"):
        train_cmd(str(cfg), ["synthetic:10"], run)
    assert len((run / "log.csv").read_text().splitlines()) == 3  # header + 2 epochs (resume: test_model_streaming)

    onnx = tmp_path / "m.onnx"
    export_cmd(run, onnx)  # in-process: torch is loaded here already (its JSON goes to stdout)
    report = json.loads(capsys.readouterr().out)
    assert report["offline_max_abs_err"] <= 1e-4 and report["step_max_abs_err"] <= 1e-4

    res = model_cmd("evaluate", "--model", str(onnx), "--data", "synthetic-test:2", "--out", str(tmp_path / "e.json"),
                    "--streaming")
    assert res.returncode == 0, res.stderr
    rep = json.loads((tmp_path / "e.json").read_text())
    assert rep["mode"] == "streaming" and rep["baseline"]["overall"]["utterances"] == 2
    assert "bilabial_closure_rate" in res.stdout and "closure_decision" not in rep  # the model's own

    res = model_cmd("evaluate", "--model", str(onnx), "--data", "synthetic-test:1", "--no-baseline",
                    "--closure-bias", "-1", "--out", str(tmp_path / "c.json"))
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "c.json").read_text())["closure_decision"] == {"gain": 1.0, "bias": -1.0}
    res = model_cmd("evaluate", "--model", str(onnx), "--data", "synthetic-test:1", "--conditions", "clean",
                    "--out", str(tmp_path / "k.json"))
    assert res.returncode == 0, res.stderr
    conds = json.loads((tmp_path / "k.json").read_text())["conditions"]
    assert list(conds) == ["clean"] and "pause_open_rate" in conds["clean"]["overall"]
    with pytest.raises(AnimafaceError, match=re.escape("condition 'jungle 3 dB': use one of clean")):
        evaluate_cmd(str(onnx), "synthetic-test:1", conditions="jungle 3 dB")
    with pytest.raises(AnimafaceError, match="also an input"):
        evaluate_cmd(str(onnx), "synthetic-test:1", out=onnx)
    res = model_cmd("infer", str(tmp_path / "nothing.wav"), "--out", str(tmp_path / "p.csv"), "--model", str(onnx),
                    "--closure-gain", "0")
    assert res.returncode == 2 and "gain must be a positive number" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("call,expect", [
    (lambda d: train_cmd("streaming", ["synthetic:x"], d / "r"), "expected synthetic:N"),
    (lambda d: train_cmd("nope", ["synthetic:4"], d / "r"), "neither a config file nor a shipped"),
    (lambda d: train_cmd("streaming", [str(d / "missing_dir")], d / "r"), "data folder not found"),
    (lambda d: export_cmd(d / "no_run", d / "m.onnx"), "no best.pt"),
    (lambda d: infer_cmd(d / "x.wav", d / "p.csv", fmt="xml"), "--format 'xml'"),
])
def test_command_errors(tmp_path: Path, call: object, expect: str) -> None:
    with pytest.raises(AnimafaceError, match=re.escape(expect)):
        call(tmp_path)  # type: ignore[operator]


def test_errors_are_one_line_without_traceback(tmp_path: Path) -> None:
    res = model_cmd("infer", str(tmp_path / "x.wav"), "--out", str(tmp_path / "p.csv"), "--format", "xml")
    assert res.returncode == 2, res.stderr
    assert "--format 'xml'" in res.stderr and "Traceback" not in res.stderr
