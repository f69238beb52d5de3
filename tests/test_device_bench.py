"""experiments.device_bench --tiny on the CPU: one JSON with every case measured (finite,
positive numbers), the markdown table printed, the budget recording cases as skipped."""

from __future__ import annotations

import json
import math

import pytest

from experiments import device_bench


def _positive(row: dict, key: str) -> None:
    v = row[key]
    assert isinstance(v, (int, float)) and not isinstance(v, bool), (row["case"], key, v)
    assert math.isfinite(v) and v > 0, (row["case"], key, v)


def test_tiny_run_measures_every_case(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert device_bench.main(["--tiny", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["tiny"] is True and data["jax"] and data["device"]["kind"]
    assert [row["case"] for row in data["cases"]] == list(device_bench.CASE_NAMES)
    for row in data["cases"]:
        assert row["status"] == "ok", row
        for key in ("compile_s", "step_s", "rate"):
            _positive(row, key)
        assert row["times_s"] and all(math.isfinite(t) and t > 0 for t in row["times_s"]), row
        assert row["unit"].endswith("/s")
        if row["case"] in device_bench.NETWORK_CASES:
            for key in ("params", "peak_bytes", "batch", "iters"):
                _positive(row, key)
            assert row["xla_bytes"]["peak"] > 0
        if row["case"] in device_bench.EVENT_CASES:
            _positive(row, "events")
            assert row["device"].startswith("cpu")
        if row["case"].startswith("preprocess-frames"):
            _positive(row, "events_per_s")
    # the training cases of --tiny share one setup: the first compiles, the others reuse it
    train = [r for r in data["cases"] if r.get("kind") == "train"]
    assert "compiled_by" not in train[0] and all(r["compiled_by"] == train[0]["case"] for r in train[1:])
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed
    printed = capsys.readouterr().out
    assert "| case | device | size | compile s | median s | rate | memory GB | note |" in printed
    for name in device_bench.CASE_NAMES:
        assert f"| {name} |" in printed


def test_budget_skips_cases_and_still_writes_the_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert device_bench.main(["--tiny", "--out", str(out), "--budget-s", "0",
                              "--cases", "ts-cpu,sample-depth-map"]) == 0
    rows = json.loads(out.read_text())["cases"]
    assert [(r["case"], r["status"]) for r in rows] == [("ts-cpu", "skipped"), ("sample-depth-map", "skipped")]
    assert "skipped" in capsys.readouterr().out


def test_unknown_case_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        device_bench.main(["--cases", "nope"])
    assert exc.value.code == 2 and "unknown case" in capsys.readouterr().err
