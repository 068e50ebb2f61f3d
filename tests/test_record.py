"""ldpd.record: MCAP recording, reading back, crash recovery, rendering, and the replay CLI.

Everything runs on synthetic frames from a tiny deterministic generator (no simulator).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from ldpd.record import RecordError, RunRecorder, list_episodes, load_episode, recover

SRC = Path(__file__).resolve().parents[1] / "src"
TESTS = Path(__file__).resolve().parent
ACTIONS = ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]

ROAD = {
    "lanes": [
        {"id": "a-b-0", "points": [[0.0, 0.0], [320.0, 0.0]], "width": 4.0, "kind": "straight",
         "forbidden": False},
        {"id": "b-c-0", "points": [[320.0, 0.0], [520.0, 0.0]], "width": 4.0,
         "kind": "straight", "forbidden": False},
        {"id": "j-k-0", "points": [[0.0, 10.5], [220.0, 10.5]], "width": 4.0,
         "kind": "straight", "forbidden": True},
        {"id": "k-b-0", "points": [[220.0 + 10 * i, 4.0 + 3.25 * (1 + math.cos(math.pi * i / 10))]
                                   for i in range(11)], "width": 4.0, "kind": "sine",
         "forbidden": True},
        {"id": "b-c-1", "points": [[320.0, 4.0], [420.0, 4.0]], "width": 4.0,
         "kind": "straight", "forbidden": True},
    ],
    "length": 520.0,
}
CONFIG = {"scenario": 1, "density": "easy", "duration": 20.0, "ends": [220.0, 100.0, 100.0, 100.0],
          "obs_scale": {"x": 150.0, "y": 12.0}, "inf_value": float("inf")}


def fake_frames(episode: int, steps: int, n_cav: int = 3, n_hv: int = 2, slots: int = 4,
                k: int = 3, f: int = 5, crash_at: int | None = None, special: bool = False):
    """A deterministic episode: vehicles driving along +x; the last HV leaves 2 steps early."""
    rng = np.random.default_rng(1000 + episode)
    n = n_cav + n_hv
    ids = np.arange(n, dtype=np.int64) * 7 + episode
    kind = np.array([0] * n_cav + [1] * n_hv, dtype=np.int8)
    x0 = np.linspace(150.0, 10.0, n)
    y = np.array([0.0, 10.5, 0.0, 10.5, 0.0][:n] + [0.0] * max(0, n - 5))
    v = 20.0 + np.arange(n, dtype=float)
    frames = []
    for s in range(steps):
        t = round(0.2 * s, 6)
        keep = n if s < steps - 2 else n - 1  # a vehicle leaves the scene
        crashed = np.zeros(keep, bool)
        if crash_at is not None and s >= crash_at:
            crashed[0] = True
        vid = np.full(slots, -1, np.int64)
        vid[:n_cav] = ids[:n_cav]
        obs = rng.standard_normal((slots, k, f)).astype(np.float32)
        if special and s == 1:
            obs[0, 0, 0] = np.inf
            obs[0, 0, 1] = -np.inf
            obs[1, 1, 1] = np.nan
        frame = {
            "step": s,
            "t": t,
            "vehicles": {
                "id": ids[:keep].copy(), "kind": kind[:keep].copy(),
                "x": (x0 + v * t)[:keep], "y": y[:keep].copy(),
                "heading": (0.01 * np.sin(s + np.arange(keep))).astype(float),
                "speed": v[:keep].astype(np.float32),
                "length": np.full(keep, 5.0), "width": np.full(keep, 2.0),
                "lane": ["a-b-0" if yy < 5 else "j-k-0" for yy in y[:keep]],
                "alive": np.ones(keep, bool), "crashed": crashed,
            },
            "agents": {
                "vehicle_id": vid, "observation": obs,
                "action_mask": rng.random((slots, 5)) < 0.7,
                "action": rng.integers(0, 5, slots),
                "reward": rng.standard_normal(slots), "alive": vid >= 0,
            },
        }
        if s % 2 == 0:
            frame["teacher"] = {
                "action": rng.integers(0, 5, slots),
                "corrected": np.array([s % 4 == 0] + [False] * (slots - 1)),
                "reasoning": [f"ep{episode} s{s} a{i}: merge after the truck" if i % 2 == 0
                              else "" for i in range(slots)],
            }
        if special and s == 2:
            frame["info"] = {"merged": np.bool_(True), "gap": np.float32(3.5), "who": (1, 2)}
        frames.append(frame)
    return frames


def metrics_for(episode: int, steps: int, crash: bool = False) -> dict:
    return {"success": not crash, "collision": crash, "avg_speed": 23.5 + episode,
            "pet": [1.5, float("inf")], "reward": 10.0 - episode, "n_cav": 3, "n_hv": 2,
            "steps": steps, "teacher_corrections": 2}


def meta_for(episode: int, phase: str = "eval") -> dict:
    return {"seed": episode, "phase": phase, "scenario": 1, "density": "easy", "n_cav": 3,
            "n_hv": 2}


def assert_same(a, b, where="frame"):
    """Exact equality, dtype and shape included (NaN equal to NaN)."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), f"{where}: {type(b)} is not an ndarray"
        assert a.dtype == b.dtype, f"{where}: dtype {b.dtype} != {a.dtype}"
        assert a.shape == b.shape, f"{where}: shape {b.shape} != {a.shape}"
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f"{where}: values differ"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys {set(b)} != {set(a)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), f"{where}: {b!r} != {a!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.generic):
        assert isinstance(b, np.generic) and a.dtype == b.dtype and a == b, f"{where}: {b!r}"
    elif isinstance(a, float) and math.isnan(a):
        assert isinstance(b, float) and math.isnan(b), where
    else:
        assert type(a) is type(b) and a == b, f"{where}: {b!r} != {a!r}"


def record_run(run_dir: Path, episodes: dict[int, list], per_file: int = 1, **kw) -> RunRecorder:
    with RunRecorder(run_dir, episodes_per_file=per_file, **kw) as rec:
        rec.start_run(CONFIG, ROAD)
        for e, frames in episodes.items():
            rec.start_episode(e, meta_for(e))
            for fr in frames:
                rec.log_step(fr)
            rec.end_episode(metrics_for(e, len(frames), crash=e == 2))
    return rec


# ----------------------------------------------------------------------------- round trip
def test_round_trip_every_field(tmp_path):
    eps = {0: fake_frames(0, 6, special=True), 1: fake_frames(1, 4), 2: fake_frames(2, 5,
                                                                                  crash_at=3)}
    rec = record_run(tmp_path, eps, per_file=2)
    names = sorted(p.name for p in (tmp_path / "mcap").iterdir())
    assert names == ["ep_000000-000001.mcap", "ep_000002.mcap"]
    assert [p.name for p in rec.files] == names

    infos = list_episodes(tmp_path)
    assert [(i.episode, i.steps, i.outcome) for i in infos] == [
        (0, 6, "success"), (1, 4, "success"), (2, 5, "collision")]
    assert infos[2].collisions == 1 and infos[0].teacher_corrections == 2
    assert infos[1]["reward"] == 9.0 and infos[1].meta == meta_for(1)

    for e, frames in eps.items():
        ep = load_episode(tmp_path, e)
        assert ep["complete"] and ep["episode"] == e
        assert_same(CONFIG, ep["config"], "config")
        assert_same(ROAD, ep["road"], "road")
        assert_same(meta_for(e), ep["meta"], "meta")
        assert_same(metrics_for(e, len(frames), crash=e == 2), ep["metrics"], "metrics")
        assert len(ep["frames"]) == len(frames)
        for i, (want, got) in enumerate(zip(frames, ep["frames"])):
            assert_same(want, got, f"ep{e}.frame{i}")
    # a single file path works too, and the special values survived
    ep0 = load_episode(tmp_path / "mcap" / names[0], 0)
    obs = ep0["frames"][1]["agents"]["observation"]
    assert obs[0, 0, 0] == np.inf and obs[0, 0, 1] == -np.inf and np.isnan(obs[1, 1, 1])


def test_scene_decodes_with_protobuf_support(tmp_path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    frames = fake_frames(0, 5, crash_at=2)
    record_run(tmp_path, {0: frames})
    path = tmp_path / "mcap" / "ep_000000.mcap"
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        scenes = [(m.log_time, msg) for _, _, m, msg in
                  reader.iter_decoded_messages(topics=["/scene"], log_time_order=False)]
    assert len(scenes) == 1 + len(frames)
    road = scenes[0][1]
    assert [e.id for e in road.entities] == ["road"]
    assert len(road.entities[0].lines) == 3 * len(ROAD["lanes"])  # strip + two edges per lane
    assert road.deletions and road.deletions[0].type == 1  # ALL: clear the previous episode
    for (_, msg), fr in zip(scenes[1:], frames):
        v = fr["vehicles"]
        want = [f"vehicle/{i}" for i in v["id"].tolist()]
        assert [e.id for e in msg.entities] == want
        for ent, L, W, crashed, kind in zip(msg.entities, v["length"], v["width"], v["crashed"],
                                            v["kind"]):
            assert ent.frame_id == "map" and len(ent.cubes) == 1
            cube = ent.cubes[0]
            assert (cube.size.x, cube.size.y, cube.size.z) == (L, W, 1.5)
            if crashed:
                assert cube.color.r > 0.8 and cube.color.g < 0.2
            elif kind == 0:
                assert cube.color.b > 0.8
            else:
                assert abs(cube.color.r - cube.color.b) < 1e-6
    # the HV that left the scene is deleted, not left standing
    last = scenes[-1][1]
    assert [d.id for d in scenes[-2][1].deletions] == [f"vehicle/{frames[0]['vehicles']['id'][-1]}"]
    assert not last.deletions

    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        logs = [msg for _, _, _, msg in
                reader.iter_decoded_messages(topics=["/teacher/log"], log_time_order=False)]
    teacher_steps = [fr for fr in frames if "teacher" in fr]
    assert len(logs) == 3 * len(teacher_steps)  # one per valid agent slot
    first = logs[0]
    assert first.level == 3 and "corrected" in first.message  # WARNING when corrected
    assert ACTIONS[int(teacher_steps[0]["teacher"]["action"][0])] in first.message
    assert logs[1].level == 2  # INFO


def test_skipped_training_episodes_and_close_mid_episode(tmp_path):
    from mcap.reader import make_reader

    rec = RunRecorder(tmp_path, train_every=2)
    rec.start_run(CONFIG, ROAD)
    assert rec.start_episode(1, meta_for(1, "train")) is False
    for fr in fake_frames(1, 3):
        rec.log_step(fr)
    assert rec.end_episode({"success": True}) is None
    assert rec.start_episode(2, meta_for(2, "train")) is True
    for fr in fake_frames(2, 3):
        rec.log_step(fr)
    rec.close()  # mid-episode: the file is finished, the episode kept as incomplete
    names = sorted(p.name for p in (tmp_path / "mcap").iterdir())
    assert names == ["ep_000002.mcap"]
    (info,) = list_episodes(tmp_path)
    assert (info.episode, info.steps, info.outcome, info.complete) == (2, 3, "incomplete", False)
    with open(tmp_path / "mcap" / names[0], "rb") as fh:
        assert make_reader(fh).get_summary() is not None


# ----------------------------------------------------------------------------- crash safety
WRITER = textwrap.dedent("""
    import os, sys, time
    sys.path[:0] = [{src!r}, {tests!r}]
    from ldpd.record import RunRecorder
    from test_record import CONFIG, ROAD, fake_frames, meta_for, metrics_for
    run, marker, per_file, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), 40
    rec = RunRecorder(run, episodes_per_file=per_file, chunk_size=8 * 1024)
    rec.start_run(CONFIG, ROAD)
    for e in range(100):
        rec.start_episode(e, meta_for(e))
        for s, fr in enumerate(fake_frames(e, steps, k=6, f=8)):
            rec.log_step(fr)
            if e == 3 and s == 30:
                with open(marker + ".mid", "w") as fh:
                    fh.write("mid")
                time.sleep(60)  # killed here, mid-episode
        rec.end_episode(metrics_for(e, steps))
        with open(marker, "a") as fh:
            fh.write(f"{{e}} {{steps}}\\n")
            fh.flush()
            os.fsync(fh.fileno())
""")


@pytest.fixture(scope="module")
def killed_runs(tmp_path_factory):
    """Two writers (1 and 2 episodes per file) killed with SIGKILL in episode 3's 31st step."""
    tmp = tmp_path_factory.mktemp("killed")
    script = WRITER.format(src=str(SRC), tests=str(TESTS))
    procs = {}
    for per_file in (1, 2):
        run, marker = tmp / f"run{per_file}", tmp / f"done{per_file}.txt"
        procs[per_file] = (run, marker, subprocess.Popen(
            [sys.executable, "-c", script, str(run), str(marker), str(per_file)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    deadline = time.monotonic() + 60
    out = {}
    for per_file, (run, marker, proc) in procs.items():
        mid = Path(str(marker) + ".mid")
        while not mid.exists():
            if proc.poll() is not None:
                pytest.fail(f"writer exited early: {proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                proc.kill()
                pytest.fail("writer did not reach the middle of episode 3")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
        done = {int(a): int(b)
                for a, b in (line.split() for line in marker.read_text().splitlines())}
        out[per_file] = (run, done)
    return out


@pytest.mark.parametrize("per_file, files", [
    (1, ["ep_000000.mcap", "ep_000001.mcap", "ep_000002.mcap", "ep_000003.mcap.part"]),
    (2, ["ep_000000-000001.mcap", "ep_000002.mcap.part"]),
])
def test_sigkill_keeps_every_finished_episode(killed_runs, per_file, files, capsys):
    run, done = killed_runs[per_file]
    assert done == {0: 40, 1: 40, 2: 40}
    assert sorted(p.name for p in (run / "mcap").iterdir()) == files
    infos = {i.episode: i for i in list_episodes(run)}
    assert sorted(infos) == [0, 1, 2, 3]
    for e, steps in done.items():
        assert infos[e].complete and infos[e].outcome == "success"
        assert infos[e].steps == steps
    # the episode in progress: listed as incomplete with the frames that reached the disk
    part = infos[3]
    assert part.outcome == "incomplete" and not part.complete
    assert 0 < part.steps <= 31
    ep = load_episode(run, 3)
    assert not ep["complete"] and ep["metrics"] is None and len(ep["frames"]) == part.steps
    want = fake_frames(3, 40, k=6, f=8)
    for i, got in enumerate(ep["frames"]):
        assert_same(want[i], got, f"partial.frame{i}")
    for e in (1, 2):  # finished episodes, in a finished file or in the cut one
        got = load_episode(run, e)
        assert got["complete"]
        for i, (w, g) in enumerate(zip(fake_frames(e, 40, k=6, f=8), got["frames"], strict=True)):
            assert_same(w, g, f"ep{e}.frame{i}")
    code, out, err = _cli([str(run)], capsys)
    assert code == 0 and "incomplete" in out.splitlines()[-2], out + err


def test_recover_writes_an_indexed_file(killed_runs, tmp_path):
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    run, _ = killed_runs[1]
    part = run / "mcap" / "ep_000003.mcap.part"
    with open(part, "rb") as fh:  # the cut file has no footer/summary: the indexed reader fails
        with pytest.raises(McapError):
            list(make_reader(fh).iter_messages())
    out = tmp_path / "fixed.mcap"
    res = recover(part, out)
    assert res["path"] == str(out) and res["truncated"] and res["incomplete"] == 1
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics
        topics = {c.topic for c in summary.channels.values()}
        assert {"/scene", "/vehicles", "/agents", "/teacher/log"} <= topics
    (before,) = [i for i in list_episodes(part)]
    (after,) = list_episodes(out)
    assert (after.episode, after.steps, after.outcome) == (3, before.steps, "incomplete")
    assert len(load_episode(out, 3)["frames"]) == before.steps
    # default output name, next to the input
    res2 = recover(part)
    assert Path(res2["path"]) == run / "mcap" / "ep_000003.recovered.mcap"
    # ... which the directory listing then uses instead of the .part
    infos = list_episodes(run)
    assert sorted(i.episode for i in infos) == [0, 1, 2, 3]
    Path(res2["path"]).unlink()


# ----------------------------------------------------------------------------- rendering
def test_render_gif_mp4_png(tmp_path):
    import imageio.v2 as iio2
    import imageio.v3 as iio3

    from ldpd.record.render import render_frame, write_video

    frames = fake_frames(0, 7, crash_at=5)
    record_run(tmp_path, {0: frames})
    ep = load_episode(tmp_path, 0)
    img = render_frame(ep, 3, width=640)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[1] == 640 and img.shape[0] % 16 == 0
    assert not np.array_equal(img, render_frame(ep, 4, width=640))
    assert np.array_equal(render_frame(ep, 0.61, width=640), render_frame(ep, 3, width=640))
    full = render_frame(ep, -1, width=640, camera="full")
    assert full.shape[1] == 640
    with pytest.raises(RecordError, match="out of range"):
        render_frame(ep, 7)

    gif = write_video(ep, tmp_path / "ep.gif", fps=5, width=480)
    assert iio3.imread(gif, index=None).shape[0] == len(frames)
    mp4 = write_video(ep, tmp_path / "ep.mp4", fps=5, width=480)
    with iio2.get_reader(mp4, format="FFMPEG") as rd:
        assert sum(1 for _ in rd) == len(frames)
    png = write_video(ep, tmp_path / "last.png", width=480)
    assert iio3.imread(png).shape[:2] == render_frame(ep, -1, width=480).shape[:2]


# ----------------------------------------------------------------------------- errors / CLI
def test_actions_are_the_platform_vocabulary():
    import ldpd.record
    import ldpd.vocab

    assert ldpd.record.ACTIONS is ldpd.vocab.ACTIONS and list(ldpd.record.ACTIONS) == ACTIONS


def test_reader_errors(tmp_path):
    with pytest.raises(RecordError, match="no such file"):
        list_episodes(tmp_path / "nope")
    txt = tmp_path / "notes.mcap"
    txt.write_text("this is not mcap\n")
    with pytest.raises(RecordError, match="not an MCAP file"):
        list_episodes(txt)
    record_run(tmp_path / "run", {4: fake_frames(4, 2), 5: fake_frames(5, 2)})
    with pytest.raises(RecordError, match=r"episode 9 not found.*4-5"):
        load_episode(tmp_path / "run", 9)
    assert issubclass(RecordError, ValueError)


def _cli(argv, capsys):
    from ldpd.replay import main

    with pytest.raises(SystemExit) as ex:
        sys.exit(main(argv))
    out = capsys.readouterr()
    return ex.value.code, out.out, out.err


def test_cli(tmp_path, capsys):
    run = tmp_path / "run"
    record_run(run, {0: fake_frames(0, 4), 1: fake_frames(1, 3)})
    code, out, err = _cli([str(run)], capsys)
    assert code == 0 and err == ""
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["ep", "phase", "seed"] and len(lines) == 4
    assert "success" in lines[1] and lines[-1].startswith("2 episode")

    gif = tmp_path / "e.gif"
    code, out, err = _cli([str(run), "--episode", "1", "--out", str(gif), "--width", "320"],
                          capsys)
    assert code == 0 and gif.exists(), err
    png = tmp_path / "f.png"
    code, out, err = _cli([str(run), "-e", "0", "--frame", "0.4s", "--out", str(png)], capsys)
    assert code == 0 and png.exists(), err

    txt = tmp_path / "fake.mcap"
    txt.write_text("hello\n")
    for argv, what in (([str(tmp_path / "missing")], "no such file"),
                       ([str(txt)], "not an MCAP file"),
                       ([str(run), "--episode", "7", "--out", str(tmp_path / "x.mp4")],
                        "episode 7 not found"),
                       ([str(run), "--out", str(tmp_path / "x.gif")], "--episode is required"),
                       ([str(run), "--bogus"], "unrecognized arguments")):
        code, out, err = _cli(argv, capsys)
        assert code == 2, argv
        assert err.count("\n") == 1 and err.startswith("ldpd.replay: error: ") and what in err, err
        assert "Traceback" not in err


def test_cli_subprocess_error_is_one_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(SRC))
    txt = tmp_path / "plain.mcap"
    txt.write_text("not mcap")
    r = subprocess.run([sys.executable, "-m", "ldpd.replay", str(txt)], capture_output=True,
                       text=True, env=env, timeout=60)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"ldpd.replay: error: {txt}: not an MCAP file "
                                     "(bad magic bytes)"]
