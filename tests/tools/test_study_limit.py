"""tools/study_limit.py in its quick form: every scene and method measured, the section spliced into
accuracy.md between its markers (kept when run again), the pictures written."""
import json

import numpy as np
import pytest

from tools import study_limit


@pytest.mark.slow
def test_quick_limit_study_writes_its_section(tmp_path):
    md = tmp_path / "accuracy.md"
    md.write_text("# other study\n\nkept text\n")
    res = study_limit.run(quick=True, cycles=False, out_dir=tmp_path, log=lambda *a: None)
    text = md.read_text()
    assert text.startswith("# other study") and "kept text" in text
    assert text.count(study_limit.MARK_BEGIN) == 1 and text.count(study_limit.MARK_END) == 1
    names = [s["scene"] for s in res["scenes"]]
    assert names == list(study_limit.ANALYTIC)
    for sc in res["scenes"]:
        methods = [r["method"] for r in sc["rows"]]
        assert methods[0].startswith("SSSR, first frame") and any(m.startswith("limit (K") for m in methods)
        for r in sc["rows"]:
            assert np.isfinite(r["all_rmse"]) and r["all_rmse"] >= 0
        assert (tmp_path / f"accuracy_limit_{sc['scene']}.png").stat().st_size > 5000
        assert f"accuracy_limit_{sc['scene']}.png" in text
    assert [s["scene"] for s in res["hd"]] == list(study_limit.ANALYTIC)
    assert all(s["width"] == study_limit.QUICK["hd_resolution"][0] for s in res["hd"])
    assert [s["scene"] for s in res["moving"]] == list(study_limit.MOVING)
    assert all(s["pixels_per_frame"] > 0.5 for s in res["moving"])
    for key in ("mirror", "mirror_hd", "glossy", "moving"):
        assert res["verdict"][key]["scenes"] and np.isfinite(res["verdict"][key]["median"]), key
    assert text.count("target <=") == 4
    data = json.loads((tmp_path / "accuracy_limit.json").read_text())
    assert [s["scene"] for s in data["scenes"]] == names
    assert "Before / after" not in text
    (tmp_path / study_limit.BEFORE_JSON).write_text((tmp_path / "accuracy_limit.json").read_text())
    study_limit.run(quick=True, cycles=False, out_dir=tmp_path, log=lambda *a: None)
    again = md.read_text()
    assert again.count(study_limit.MARK_BEGIN) == 1 and "kept text" in again
    assert "Before / after" in again and "| **median** |" in again
    assert "0 limit traces computed" in again    # the second run takes every limit from the cache
