"""The run's report: one typed record, read by key, serialised strictly
and written atomically."""

import json
import math

import numpy as np
import pytest

from shaping.report import UNSET, ShapingReport, strict_json, write_report


def _report(**over) -> ShapingReport:
    fields = {f: None for f in ShapingReport.__dataclass_fields__ if ShapingReport.__dataclass_fields__[f].default
              is not UNSET}
    fields.update(scenario="s", object="sponge", success=True, stop_reason="converged", iterations=3,
                  estimated_error_m=[0.1, math.nan, 0.03], true_error_m=[], timing_ms={}, stages_s={})
    fields.update(over)
    return ShapingReport(**fields)


def test_a_report_reads_by_key_and_refuses_unknown_keys():
    r = _report()
    assert r["success"] is True and r.iterations == 3
    with pytest.raises(KeyError, match="no key 'succes'"):
        r["succes"]
    # keys that do not apply to a run are not in it, and reading one is an error, as in the JSON
    assert "camera_png" not in r and "camera_png" not in r.to_dict()
    with pytest.raises(KeyError):
        r["camera_png"]
    r.camera_png = "out/camera.png"
    assert r["camera_png"] == "out/camera.png" and list(r.to_dict())[-1] == "camera_png"
    assert r.get("correction_passes", 7) == 7


def test_the_report_is_strict_json_in_field_order(tmp_path):
    r = _report(min_joint_limit_margin_rad=np.float64(0.5), iterations_blind=np.int64(0))
    d = strict_json(r)
    assert d["estimated_error_m"] == [0.1, None, 0.03]  # NaN is null
    assert isinstance(d["iterations_blind"], int) and isinstance(d["min_joint_limit_margin_rad"], float)
    assert list(d) == [k for k in ShapingReport.__dataclass_fields__ if k in r]
    path = tmp_path / "out" / "report.json"
    write_report(path, r)
    assert json.loads(path.read_text()) == d
    assert [p.name for p in path.parent.iterdir()] == ["report.json"]  # no temporary file left


def test_a_report_that_cannot_be_written_leaves_the_old_one_whole(tmp_path):
    path = tmp_path / "report.json"
    write_report(path, {"a": 1})
    with pytest.raises(TypeError):
        write_report(path, {"a": object()})  # not JSON: nothing is written
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]


def test_a_report_cut_short_by_a_full_disk_leaves_the_old_one_whole(tmp_path, monkeypatch):
    """The disk fills half way through writing the new report: the old one
    is still there, whole, and nothing half-written is left beside it."""
    import errno
    import pathlib

    path = tmp_path / "report.json"
    write_report(path, {"a": 1})
    real = pathlib.Path.write_text

    def half_then_full(self, text, *args, **kw):
        real(self, text[: len(text) // 2], *args, **kw)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pathlib.Path, "write_text", half_then_full)
    with pytest.raises(OSError, match="No space left"):
        write_report(path, {"a": 2, "b": "x" * 1000})
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]
