import math

from unimem_sim.scoring import score_episode


def ev(*names):
    return [{"event": n, "frame": i} for i, n in enumerate(names)]


FINAL = {"start_xy": [0.0, 0.0], "box_xy": [0.0, 0.0], "lifted": False}


def test_updown_exact_counts():
    assert score_episode("UpDown", ev("grabbed box", "retracted", "placed box"), {}, FINAL).success
    extra = ev("grabbed box", "retracted", "placed box", "grabbed box", "retracted", "placed box")
    assert not score_episode("UpDown", extra, {}, FINAL).success
    assert not score_episode("UpDown", ev("grabbed box", "retracted"), {}, FINAL).success
    held = dict(FINAL, lifted=True)
    assert not score_episode("UpDown", ev("grabbed box", "retracted", "placed box"), {}, held).success


def test_updown3_subtask_metric():
    two = ev(*(["grabbed box", "retracted", "placed box"] * 2))
    s = score_episode("UpDown3Times", two, {}, FINAL)
    assert not s.success and math.isclose(s.metric, 2 / 3)
    three = ev(*(["grabbed box", "retracted", "placed box"] * 3))
    assert score_episode("UpDown3Times", three, {}, FINAL).success


def test_spatial_gaussian():
    fin = dict(FINAL, box_xy=[0.05, 0.0])
    s = score_episode("UpDownSpatial", ev("grabbed box", "retracted", "placed box"), {}, fin)
    assert math.isclose(s.metric, math.exp(-0.5)) and not s.success
    s = score_episode("UpDownSpatial", ev("grabbed box", "retracted", "placed box"), {}, dict(FINAL, box_xy=[0.01, 0]))
    assert s.success and s.metric > 0.97
    assert score_episode("UpDownSpatial", ev("grabbed box"), {}, dict(FINAL, lifted=True)).metric == 0.0


def test_occluded_tap_side_match():
    lay = {"target_side": "left"}
    ok = ev("grabbed box", "dropped left", "retracted", "tapped left basket")
    assert score_episode("OccludedTap", ok, lay, FINAL).success
    bad = ev("grabbed box", "dropped left", "retracted", "tapped right basket", "tapped left basket")
    assert not score_episode("OccludedTap", bad, lay, FINAL).success
    assert not score_episode("OccludedTap", ev("grabbed box", "dropped left"), lay, FINAL).success


def test_plate_recall_match_and_xy():
    lay = {"start_plate": 2}
    tap = [{"event": "tapped plate", "frame": 9, "plate": 2, "eef_xy": [0.1, 0.0]}]
    s = score_episode("PlateRecall", tap, lay, FINAL)
    assert s.success and math.isclose(s.details["xy_score"], math.exp(-0.5))
    wrong = [{"event": "tapped plate", "frame": 9, "plate": 1, "eef_xy": [0.0, 0.0]}]
    assert not score_episode("PlateRecall", wrong, lay, FINAL).success
    assert not score_episode("PlateRecall", [], lay, FINAL).success


def test_score_cli_errors_exit_2(tmp_path, capsys):
    from unimem_sim.__main__ import main

    assert main(["score", str(tmp_path / "missing")]) == 2
    bad = tmp_path / "rollouts_x.jsonl"
    bad.write_text('{"task": "UpDown"}\n')
    assert main(["score", str(bad)]) == 2
    assert "rollouts_x.jsonl:1" in capsys.readouterr().err
