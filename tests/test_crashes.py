"""ldpd.crashes / ``ldpd.replay --crashes``: each recorded collision classified from the MCAP
file alone, by the lanes the two vehicles were on a step before and who was behind."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ldpd.crashes import episode_crashes
from ldpd.record import RunRecorder, load_episode
from ldpd.record.errors import RecordError
from test_record import CONFIG, ROAD, _cli

MERGE_ROAD = {**ROAD, "merge_lane": "b-c-1", "conflict_lane": "b-c-0", "merge_zone": [320.0, 420.0]}


def _frame(step, x, y, lane, kind, crashed, speed=None):
    n = len(x)
    return {"step": step, "t": 0.2 * step, "vehicles": {
        "id": np.arange(n, dtype=np.int64), "kind": np.asarray(kind, dtype=np.int8),
        "x": np.asarray(x, float), "y": np.asarray(y, float), "heading": np.zeros(n),
        "speed": np.asarray(speed if speed is not None else [25.0] * n, float),
        "length": np.full(n, 5.0), "width": np.full(n, 2.0), "lane": list(lane),
        "alive": ~np.asarray(crashed, bool), "crashed": np.asarray(crashed, bool)}}


def _episodes():
    """0: a CAV on the merge lane (y 4) cuts into an HV on the main lane at x 340; 1: an HV
    at 22 m/s runs into a CAV braking ahead of it on the main road (x 200), while an HV crashes
    into the obstacle at the merge lane's end (x 418); 2: no collision."""
    ok = [False] * 3
    merge = [_frame(0, [330.0, 335.0, 100.0], [4.0, 0.0, 0.0], ["b-c-1", "b-c-0", "a-b-0"],
                    [0, 1, 0], ok, [24.0, 26.0, 25.0]),
             _frame(1, [338.0, 340.5, 105.0], [1.5, 0.0, 0.0], ["b-c-0", "b-c-0", "a-b-0"],
                    [0, 1, 0], [True, True, False])]
    rear = [_frame(0, [190.0, 196.0, 410.0], [0.0, 0.0, 4.0], ["a-b-0", "a-b-0", "b-c-1"],
                   [1, 0, 1], ok, [22.0, 12.0, 20.0]),
            _frame(1, [194.5, 198.0, 418.0], [0.0, 0.0, 4.0], ["a-b-0", "a-b-0", "b-c-1"],
                   [1, 0, 1], [True, True, True])]
    clean = [_frame(k, [100.0 + 5 * k], [0.0], ["a-b-0"], [0], [False]) for k in range(3)]
    return {0: merge, 1: rear, 2: clean}


def _record(run):
    with RunRecorder(run) as rec:
        rec.start_run(CONFIG, MERGE_ROAD)
        for e, frames in _episodes().items():
            rec.start_episode(e, {"seed": e, "phase": "final" if e else "eval", "scenario": 1,
                                  "density": "easy", "n_cav": 2, "n_hv": 1})
            for fr in frames:
                rec.log_step(fr)
            crash = e != 2
            rec.end_episode({"success": not crash, "collision": crash, "avg_speed": 20.0,
                             "pet": [], "reward": 1.0, "n_cav": 2, "n_hv": 1,
                             "steps": len(frames)})


def test_each_collision_kind_from_the_recording(tmp_path):
    _record(tmp_path / "run")
    merge = episode_crashes(load_episode(tmp_path / "run", 0))
    assert merge == [{"step": 1, "kind": "merge", "who": "CAV-HV", "behind": None,
                      "where": "main lane at the merge / merge lane", "x": 339.2,
                      "speed": [24.0, 26.0], "ids": [0, 1]}]
    rear, obstacle = episode_crashes(load_episode(tmp_path / "run", 1))
    assert (rear["kind"], rear["who"], rear["behind"], rear["where"], rear["x"]) == \
        ("rear_end", "CAV-HV", "HV", "main road", 196.2)
    assert rear["speed"] == [22.0, 12.0]  # the step before: the rear one was 10 m/s faster
    assert (obstacle["kind"], obstacle["who"], obstacle["where"], obstacle["ids"]) == \
        ("obstacle", "HV", "merge lane", [2])


def test_replay_crashes_table_and_errors(tmp_path, capsys):
    _record(tmp_path / "run")
    code, out, err = _cli([str(tmp_path / "run"), "--crashes"], capsys)
    assert code == 0 and err == ""
    assert out.splitlines()[0] == "3 episode(s), 2 with a collision, 3 collision(s)"
    assert "rear_end (HV behind)   CAV-HV   main road" in out and " 33%" in out
    code, out, _ = _cli([str(tmp_path / "run"), "--crashes", "--phase", "final", "--json"], capsys)
    got = json.loads(out)
    assert [g["episode"] for g in got] == [1, 2] and [len(g["crashes"]) for g in got] == [2, 0]
    # several runs (one per seed) pooled, episodes named run:episode
    _record(tmp_path / "run2")
    code, out, _ = _cli([str(tmp_path / "run"), str(tmp_path / "run2"), "--crashes"], capsys)
    assert code == 0 and out.splitlines()[0] == "6 episode(s), 4 with a collision, 6 collision(s)"
    assert "   1:0    1  merge" in out
    code, out, err = _cli([str(tmp_path / "run"), str(tmp_path / "run2")], capsys)
    assert code == 2 and "only --crashes and --reward-terms read several" in err
    for argv, what in ((["--crashes", "--phase", "bogus"], "has phases eval, final"),
                       (["--phase", "final"], "--phase goes with --crashes"),
                       (["--crashes", "--out", "x.png"], "takes no --out"),
                       (["--crashes", "--recover"], "one at a time")):
        code, out, err = _cli([str(tmp_path / "run"), *argv], capsys)
        assert code == 2 and what in err and err.count("\n") == 1, err


def test_a_vehicle_into_a_wreck_of_an_earlier_frame(tmp_path):
    """Two HVs collide at x 200 (step 1); at step 2 a CAV runs into them: a wreck, not a
    collision of its own kind, and not unpaired."""
    lanes = ["a-b-0"] * 3
    frames = [_frame(0, [200.0, 204.0, 150.0], [0.0] * 3, lanes, [1, 1, 0], [False] * 3),
              _frame(1, [201.0, 204.5, 170.0], [0.0] * 3, lanes, [1, 1, 0], [True, True, False]),
              _frame(2, [201.0, 204.5, 196.5], [0.0] * 3, lanes, [1, 1, 0], [True, True, True],
                     [0.0, 0.0, 25.0])]
    got = episode_crashes({"road": MERGE_ROAD, "frames": frames})
    assert [(c["step"], c["kind"], c["who"]) for c in got] == [(1, "rear_end", "HV-HV"),
                                                              (2, "wreck", "CAV-HV")]
    assert got[1]["ids"] == [2, 0] and got[1]["where"] == "main road"


def test_a_recording_without_the_fields_is_one_clear_error():
    frames = _episodes()[0]
    del frames[1]["vehicles"]["crashed"]
    with pytest.raises(RecordError, match="frame 1 has no vehicle field crashed"):
        episode_crashes({"file": "x.mcap", "episode": 0, "road": MERGE_ROAD, "frames": frames})
