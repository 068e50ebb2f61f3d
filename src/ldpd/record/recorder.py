"""Record every run's rollouts to MCAP: Foxglove scene + exact JSON frames, crash-safe per episode.

Usage (the training / evaluation loop)::

    with RunRecorder(run_dir, train_every=100) as rec:
        rec.start_run(config, road)
        for ep in ...:
            rec.start_episode(ep, {"seed": s, "phase": "train", ...})
            for frame in rollout:
                rec.log_step(frame)
            rec.end_episode(metrics)

Files go to ``run_dir/mcap/``. The file being written is ``<prefix>_<first>.mcap.part``; when its
last episode ends it is finished (summary, indexes) and renamed ``<prefix>_<first>.mcap`` (one
episode) or ``<prefix>_<first>-<last>.mcap``. After every episode the writer flushes its chunk
and the OS file buffer, so a SIGKILL loses at most the episode in progress. See docs/record.md.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from ldpd import __version__
from ldpd.vocab import action_name

from . import _codec
from ._format import (FORMAT_VERSION, JSON_SCHEMAS, META_EPISODE, META_FILE,
                      PART_SUFFIX, RESERVED, T_AGENTS, T_CONFIG, T_EP_METRICS, T_EP_START,
                      T_EXTRA, T_ROAD, T_SCENE, T_TEACHER, T_TEACHER_LOG, T_TF, T_VEHICLES)
from .errors import RecordError

_SEC = 1_000_000_000
_COMPRESSION = {"zstd": "ZSTD", "lz4": "LZ4", None: "NONE", "none": "NONE"}
_FRAME_KEYS = ("step", "t", "vehicles", "agents", "teacher")

# Scene colours (RGBA 0..1).
_RGBA_CAV = (0.16, 0.42, 0.90, 1.0)
_RGBA_HV = (0.62, 0.62, 0.62, 1.0)
_RGBA_CRASHED = (0.90, 0.12, 0.12, 1.0)
_RGBA_LANE = (0.22, 0.22, 0.24, 1.0)
_RGBA_LANE_FORBIDDEN = (0.36, 0.24, 0.22, 1.0)
_RGBA_EDGE = (0.92, 0.92, 0.92, 1.0)


def _action_names(actions: Any) -> list[str]:
    return [action_name(a) for a in np.asarray(actions).reshape(-1).tolist()]


def _lane_edges(points: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Left/right edge polylines of a centre line (N x 2), offset by +-width/2."""
    if len(points) < 2:
        return points, points
    d = np.gradient(points, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    n[n == 0] = 1.0
    normal = np.stack([-d[:, 1], d[:, 0]], 1) / n
    return points + normal * (width / 2), points - normal * (width / 2)


class _Scene:
    """Builds foxglove.SceneUpdate / Log / FrameTransform bytes (protobuf, foxglove-sdk)."""

    def __init__(self) -> None:
        import foxglove.messages as fm  # foxglove-sdk (compiled): only when scene=True

        self.fm = fm
        self.c_cav = fm.Color(r=_RGBA_CAV[0], g=_RGBA_CAV[1], b=_RGBA_CAV[2], a=_RGBA_CAV[3])
        self.c_hv = fm.Color(r=_RGBA_HV[0], g=_RGBA_HV[1], b=_RGBA_HV[2], a=_RGBA_HV[3])
        self.c_crash = fm.Color(r=_RGBA_CRASHED[0], g=_RGBA_CRASHED[1], b=_RGBA_CRASHED[2],
                                a=_RGBA_CRASHED[3])
        self.c_text = fm.Color(r=1.0, g=1.0, b=1.0, a=1.0)
        self.no_rot = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        self._road_cache: tuple[Any, list] | None = None

    @staticmethod
    def schemas() -> dict[str, Any]:
        import foxglove.messages as fm  # foxglove-sdk (compiled): only when scene=True

        return {T_SCENE: fm.SceneUpdate.get_schema(), T_TEACHER_LOG: fm.Log.get_schema(),
                T_TF: fm.FrameTransform.get_schema()}

    def ts(self, ns: int):
        return self.fm.Timestamp(ns // _SEC, ns % _SEC)

    def road(self, road: dict | None, ns: int) -> bytes:
        """Clear everything of the previous episode, then (re)draw the lanes as entity 'road'."""
        fm = self.fm
        ts = self.ts(ns)
        cached = self._road_cache
        if cached is not None and cached[0] is road:
            lines = cached[1]
        else:
            lines = self._lane_lines(road)
            self._road_cache = (road, lines)
        ent = fm.SceneEntity(timestamp=ts, frame_id="map", id="road", lines=lines)
        return fm.SceneUpdate(
            deletions=[fm.SceneEntityDeletion(timestamp=ts, type=fm.SceneEntityDeletionType.All)],
            entities=[ent]).encode()

    def _lane_lines(self, road: dict | None) -> list:
        fm = self.fm
        lines = []
        for lane in (road or {}).get("lanes", []):
            pts = np.asarray(lane.get("points", []), dtype=float).reshape(-1, 2)
            if len(pts) < 2:
                continue
            w = float(lane.get("width", 4.0))
            c = _RGBA_LANE_FORBIDDEN if lane.get("forbidden") else _RGBA_LANE
            lines.append(fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip, thickness=w, scale_invariant=False,
                points=[fm.Point3(x=float(x), y=float(y), z=-0.02) for x, y in pts.tolist()],
                color=fm.Color(r=c[0], g=c[1], b=c[2], a=c[3]), pose=fm.Pose(
                    position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=self.no_rot)))
            for edge in _lane_edges(pts, w):
                lines.append(fm.LinePrimitive(
                    type=fm.LinePrimitiveLineType.LineStrip, thickness=0.15,
                    scale_invariant=False,
                    points=[fm.Point3(x=float(x), y=float(y), z=0.0) for x, y in edge.tolist()],
                    color=fm.Color(r=_RGBA_EDGE[0], g=_RGBA_EDGE[1], b=_RGBA_EDGE[2],
                                   a=_RGBA_EDGE[3]), pose=fm.Pose(
                        position=fm.Vector3(x=0.0, y=0.0, z=0.0), orientation=self.no_rot)))
        return lines

    def vehicles(self, v: dict, ns: int, labels: dict[int, str], prev: set[int]
                 ) -> tuple[bytes, set[int], tuple[float, float] | None]:
        fm = self.fm
        ts = self.ts(ns)
        ids = np.asarray(v["id"]).tolist()
        n = len(ids)
        kind = np.asarray(v["kind"]).tolist() if "kind" in v else [1] * n
        xs = np.asarray(v["x"], dtype=float).tolist()
        ys = np.asarray(v["y"], dtype=float).tolist()
        hs = np.asarray(v["heading"], dtype=float).tolist() if "heading" in v else [0.0] * n
        ls = np.asarray(v["length"], dtype=float).tolist() if "length" in v else [5.0] * n
        ws = np.asarray(v["width"], dtype=float).tolist() if "width" in v else [2.0] * n
        alive = np.asarray(v["alive"]).tolist() if "alive" in v else [True] * n
        crashed = np.asarray(v["crashed"]).tolist() if "crashed" in v else [False] * n
        ents = []
        now: set[int] = set()
        cx = cy = 0.0
        nc = 0
        for i in range(n):
            if not alive[i]:
                continue
            vid = int(ids[i])
            now.add(vid)
            h = hs[i] * 0.5
            color = self.c_crash if crashed[i] else (self.c_cav if kind[i] == 0 else self.c_hv)
            cube = fm.CubePrimitive(
                pose=fm.Pose(position=fm.Vector3(x=xs[i], y=ys[i], z=0.75),
                             orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(h),
                                                       w=math.cos(h))),
                size=fm.Vector3(x=ls[i], y=ws[i], z=1.5), color=color)
            label = labels.get(vid)
            texts = None
            if label is not None:
                texts = [fm.TextPrimitive(
                    pose=fm.Pose(position=fm.Vector3(x=xs[i], y=ys[i], z=2.2),
                                 orientation=self.no_rot),
                    billboard=True, font_size=14.0, scale_invariant=True, color=self.c_text,
                    text=label)]
            if kind[i] == 0:
                cx += xs[i]
                cy += ys[i]
                nc += 1
            ents.append(fm.SceneEntity(timestamp=ts, frame_id="map", id=f"vehicle/{vid}",
                                       cubes=[cube], texts=texts))
        gone = prev - now
        dels = [fm.SceneEntityDeletion(timestamp=ts, type=fm.SceneEntityDeletionType.MatchingId,
                                       id=f"vehicle/{vid}") for vid in sorted(gone)]
        centroid = (cx / nc, cy / nc) if nc else None
        return fm.SceneUpdate(deletions=dels or None, entities=ents).encode(), now, centroid

    def tf(self, ns: int, xy: tuple[float, float]) -> bytes:
        fm = self.fm
        return fm.FrameTransform(timestamp=self.ts(ns), parent_frame_id="map",
                                 child_frame_id="cavs",
                                 translation=fm.Vector3(x=xy[0], y=xy[1], z=0.0),
                                 rotation=self.no_rot).encode()

    def log(self, ns: int, text: str, warning: bool, name: str) -> bytes:
        fm = self.fm
        return fm.Log(timestamp=self.ts(ns),
                      level=fm.LogLevel.Warning if warning else fm.LogLevel.Info,
                      message=text, name=name).encode()


class _OpenFile:
    def __init__(self, part: Path, fh, writer, channels: dict[str, int], stem: str) -> None:
        self.part = part
        self.fh = fh
        self.writer = writer
        self.channels = channels
        self.stem = stem
        self.episodes: list[int] = []


class RunRecorder:
    """Record a run's episodes to ``run_dir/mcap/*.mcap`` (see the module docstring).

    :param run_dir: the run's output folder; files go to ``run_dir/mcap/``.
    :param episodes_per_file: episodes per MCAP file before it is finished and a new one begun.
    :param chunk_size: MCAP chunk size (uncompressed bytes). Smaller chunks lose less of the
        episode in progress on a crash; 64 KiB costs nothing measurable in size.
    :param compression: ``"zstd"`` (default), ``"lz4"`` or ``None``.
    :param train_every: record a ``meta["phase"] == "train"`` episode only when
        ``episode % train_every == 0``; every other phase ("eval", ...) is always recorded.
        Calls for a skipped episode are cheap no-ops.
    :param scene: also write the Foxglove views (/scene, /teacher/log, /tf). JSON topics, from
        which the reader rebuilds frames, are always written.
    :param labels: put a text label (vehicle id, action) over each agent's vehicle in /scene.
    :param fsync: ``os.fsync`` after every episode and before every rename (survives power loss,
        not only a killed process; costs a disk sync per episode).
    :param prefix: file name prefix (``ep``), e.g. one per worker when several write one run_dir.
    """

    def __init__(self, run_dir: str | os.PathLike, episodes_per_file: int = 1,
                 chunk_size: int = 64 * 1024, compression: str | None = "zstd", *,
                 train_every: int = 1, scene: bool = True, labels: bool = True,
                 fsync: bool = False, prefix: str = "ep") -> None:
        from mcap.writer import CompressionType  # mcap.writer loads lz4/zstandard: on first use

        if episodes_per_file < 1:
            raise ValueError(f"episodes_per_file must be >= 1, got {episodes_per_file}")
        if train_every < 1:
            raise ValueError(f"train_every must be >= 1, got {train_every}")
        key = compression.lower() if isinstance(compression, str) else compression
        if key not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        if not prefix or "/" in prefix or os.sep in prefix:
            raise ValueError(f"bad file prefix {prefix!r}")
        self.run_dir = Path(run_dir)
        self.dir = self.run_dir / "mcap"
        self.episodes_per_file = int(episodes_per_file)
        self.chunk_size = int(chunk_size)
        self.compression = getattr(CompressionType, _COMPRESSION[key])
        self.train_every = int(train_every)
        self.write_scene = bool(scene)
        self.labels = bool(labels)
        self.fsync = bool(fsync)
        self.prefix = prefix
        self.files: list[Path] = []  # finished files, in order
        self.stats = {"episodes": 0, "frames": 0, "skipped": 0, "bytes": 0, "seconds": 0.0}
        self._config: dict | None = None
        self._road: dict | None = None
        self._cfg_msg: bytes | None = None
        self._road_msg: bytes | None = None
        self._scene = _Scene() if self.write_scene else None
        self._file: _OpenFile | None = None
        self._ep: dict | None = None
        self._t_next = 0  # run-level log-time offset (ns) of the next episode
        self._closed = False
        self._started = False
        self._skipping = False

    # ------------------------------------------------------------------ public API
    def start_run(self, config: dict, road: dict | None) -> None:
        """Remember the run's config and road; every file written afterwards repeats them."""
        t0 = time.perf_counter()
        self._check_open()
        if self._file is not None:  # a second run through the same recorder: new files
            self._end_active_incomplete()
            self._finish_file()
        cfg, cspec = _codec.to_plain(dict(config or {}))
        self._config, self._road = config, road
        self._cfg_msg = _codec.dumps({"config": cfg, "_spec": cspec,
                                      "format_version": FORMAT_VERSION})
        if road is None:  # no road: the message has no "road" (the reader gives back {})
            self._road_msg = _codec.dumps({"_spec": 0})
        else:
            rd, rspec = _codec.to_plain(dict(road))
            self._road_msg = _codec.dumps({"road": rd, "_spec": rspec})
        self._started = True
        self.stats["seconds"] += time.perf_counter() - t0

    def start_episode(self, episode: int, meta: dict | None = None) -> bool:
        """Begin an episode; returns whether it is recorded (see ``train_every``)."""
        t0 = time.perf_counter()
        self._check_open()
        if not self._started:
            raise RuntimeError("RunRecorder.start_episode() before start_run()")
        if self._ep is not None:  # the previous episode never ended: keep it as incomplete
            self._end_active_incomplete()
        meta = dict(meta or {})
        episode = int(episode)
        phase = meta.get("phase", "train")
        if phase == "train" and episode % self.train_every != 0:
            self._ep = None
            self._skipping = True
            self.stats["skipped"] += 1
            self.stats["seconds"] += time.perf_counter() - t0
            return False
        self._skipping = False
        f = self._file
        if f is not None and (len(f.episodes) >= self.episodes_per_file or episode in f.episodes):
            self._finish_file()
            f = None
        if f is None:
            f = self._open_file(episode)
        f.episodes.append(episode)
        ns = self._t_next
        mj, mspec = _codec.to_plain(meta)
        self._write(T_EP_START, ns, _codec.dumps({"episode": episode, "meta": mj, "_spec": mspec,
                                                   "wall_time": time.time()}))
        if self._scene is not None:
            self._write(T_SCENE, ns, self._scene.road(self._road, ns))
        self._ep = {"episode": episode, "meta": meta, "offset": ns, "t0": None, "frames": 0,
                    "last_ns": ns, "last_step": None, "reward": 0.0, "corrections": 0,
                    "crashed": set(), "prev_ids": set()}
        self.stats["seconds"] += time.perf_counter() - t0
        return True

    @property
    def recording(self) -> bool:
        """Whether an episode is being recorded now (False between episodes and when skipped)."""
        return self._ep is not None

    def log_step(self, frame: dict) -> None:
        """Record one decision step (see docs/record.md for the frame format)."""
        ep = self._ep
        if ep is None:
            if self._skipping or self._closed:
                return
            raise RuntimeError("RunRecorder.log_step() outside an episode (call start_episode)")
        t0 = time.perf_counter()
        try:
            vehicles = frame["vehicles"]
            step = frame["step"]
            t = frame["t"]
        except (KeyError, TypeError) as e:
            raise RecordError(f"frame lacks {e}: a frame needs 'step', 't' and 'vehicles'") \
                from None
        if not isinstance(vehicles, dict) or not {"id", "x", "y"} <= vehicles.keys():
            raise RecordError("frame['vehicles'] needs at least 'id', 'x' and 'y' arrays")
        tf = float(t)
        if ep["t0"] is None:
            ep["t0"] = tf
        ns = ep["offset"] + max(0, int(round((tf - ep["t0"]) * _SEC)))
        if ns <= ep["last_ns"] and ep["frames"]:
            ns = ep["last_ns"] + 1  # keep log times increasing even if t stalls
        idx = ep["frames"]
        head = {"episode": ep["episode"], "frame": idx, "step": _codec.encode(step)[0],
                "t": _codec.encode(t)[0]}  # t is finite (its log time is computed above)
        parts = []
        labels: dict[int, str] = {}

        agents = frame.get("agents")
        if agents is not None:
            fields, spec = self._pack(agents, "agents")
            msg = dict(head)
            msg.update(fields)
            names = None
            if "action" in agents:
                names = _action_names(agents["action"])
                msg["action_name"] = names
            msg["_spec"] = spec
            self._write(T_AGENTS, ns, _codec.dumps(msg), idx)
            parts.append("agents")
            vid = np.asarray(agents.get("vehicle_id", []))
            valid = vid >= 0
            if "reward" in agents:
                r = np.asarray(agents["reward"], dtype=float)
                if r.shape == valid.shape:
                    ep["reward"] += float(r[valid].sum())
            if self.labels and self._scene is not None and names is not None:
                for i, v_id in enumerate(vid.tolist()):
                    if v_id >= 0 and i < len(names):
                        labels[int(v_id)] = f"{v_id} {names[i]}"

        teacher = frame.get("teacher")
        if teacher is not None:
            fields, spec = self._pack(teacher, "teacher")
            msg = dict(head)
            msg.update(fields)
            tnames = _action_names(teacher["action"]) if "action" in teacher else None
            if tnames is not None:
                msg["action_name"] = tnames
            msg["_spec"] = spec
            self._write(T_TEACHER, ns, _codec.dumps(msg), idx)
            parts.append("teacher")
            corrected = (np.asarray(teacher["corrected"], dtype=bool).reshape(-1).tolist()
                         if "corrected" in teacher else [])
            ep["corrections"] += int(sum(corrected))
            if self._scene is not None:
                self._teacher_logs(ns, agents, tnames, corrected, teacher.get("reasoning"),
                                   labels)

        extra = {k: v for k, v in frame.items() if k not in _FRAME_KEYS}
        if extra:
            ej, espec = _codec.encode_dict(extra, deep=True)
            msg = dict(head)
            msg["extra"] = ej
            msg["_spec"] = espec
            self._write(T_EXTRA, ns, _codec.dumps(msg), idx)
            parts.append("extra")

        if self._scene is not None:
            data, ep["prev_ids"], centroid = self._scene.vehicles(vehicles, ns, labels,
                                                                  ep["prev_ids"])
            self._write(T_SCENE, ns, data, idx)
            if centroid is not None:
                self._write(T_TF, ns, self._scene.tf(ns, centroid), idx)

        if "crashed" in vehicles:
            crashed = np.asarray(vehicles["crashed"], dtype=bool)
            if crashed.any():
                ep["crashed"].update(np.asarray(vehicles["id"])[crashed].tolist())
        # /vehicles goes last: it commits the frame (a reader keeps a frame only if it and the
        # parts it lists are on disk).
        fields, spec = self._pack(vehicles, "vehicles")
        msg = dict(head)
        msg.update(fields)
        msg["_spec"] = spec
        top = {}
        for key, val in (("step", step), ("t", t)):
            s = _codec.encode(val)[1]
            if s != 0:
                top[key] = s
        acc = [ep["reward"], len(ep["crashed"]), ep["corrections"]]
        if not math.isfinite(acc[0]):  # a NaN/inf running reward: _acc moves into _top's spec
            top["_acc"] = _codec.to_plain(acc)[1]
        if top:
            msg["_top"] = top
        msg["_parts"] = parts
        if "_acc" not in top:
            msg["_acc"] = acc
        self._write(T_VEHICLES, ns, _codec.dumps(msg), idx)

        ep["frames"] = idx + 1
        ep["last_ns"] = ns
        ep["last_step"] = head["step"]
        self.stats["frames"] += 1
        self.stats["seconds"] += time.perf_counter() - t0

    def end_episode(self, metrics: dict | None = None) -> Path | None:
        """End the episode; returns the finished file's path when this episode completed one."""
        ep = self._ep
        if ep is None:
            if self._skipping or self._closed:
                self._skipping = False
                return None
            raise RuntimeError("RunRecorder.end_episode() outside an episode")
        t0 = time.perf_counter()
        metrics = dict(metrics) if metrics is not None else {}
        summary = self._summary(ep, metrics, complete=True)
        mj, mspec = _codec.to_plain(metrics)
        ns = ep["last_ns"] + 1_000_000
        # the summary in the message leaves out what is None (reward not finite, no frame), as
        # its schema says; the ldpd.episode metadata record keeps the nulls
        shown = {k: v for k, v in summary.items() if v is not None}
        self._write(T_EP_METRICS, ns, _codec.dumps({"episode": ep["episode"], "metrics": mj,
                                                     "_spec": mspec, "summary": shown}))
        self._close_episode(summary, ns)
        done = None
        if len(self._file.episodes) >= self.episodes_per_file:
            done = self._finish_file()
        self.stats["seconds"] += time.perf_counter() - t0
        return done

    def close(self) -> None:
        """Finish the open file (an episode still in progress is kept, marked incomplete)."""
        if self._closed:
            return
        t0 = time.perf_counter()
        try:
            self._end_active_incomplete()
            self._finish_file()
        finally:
            self._closed = True
            self.stats["seconds"] += time.perf_counter() - t0

    def __enter__(self) -> "RunRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("RunRecorder is closed")

    def _pack(self, d: dict, what: str) -> tuple[dict, dict]:
        if not isinstance(d, dict):
            raise RecordError(f"frame[{what!r}] must be a dict, got {type(d).__name__}")
        bad = RESERVED.intersection(d)
        if bad:
            raise RecordError(f"frame[{what!r}] uses reserved key(s) {sorted(bad)}")
        return _codec.pack_fields(d)

    def _teacher_logs(self, ns, agents, tnames, corrected, reasoning, labels) -> None:
        vids = (np.asarray(agents["vehicle_id"]).tolist()
                if agents is not None and "vehicle_id" in agents else None)
        n = len(tnames) if tnames is not None else (len(reasoning) if reasoning else 0)
        for i in range(n):
            vid = vids[i] if vids is not None and i < len(vids) else None
            if vid is not None and vid < 0:
                continue
            cor = bool(corrected[i]) if i < len(corrected) else False
            act = tnames[i] if tnames is not None else "?"
            why = reasoning[i] if reasoning is not None and i < len(reasoning) else ""
            who = f"agent {i}" + (f" (vehicle {vid})" if vid is not None else "")
            text = f"{who}: {act}" + (" [corrected by safety checker]" if cor else "")
            if why:
                text += f" | {why}"
            self._write(T_TEACHER_LOG, ns, self._scene.log(ns, text, cor, f"teacher/agent{i}"))
            if vid is not None and vid in labels:
                labels[vid] += f" (T:{act}{'*' if cor else ''})"

    def _summary(self, ep: dict, metrics: dict | None, complete: bool) -> dict:
        m = metrics or {}
        if not complete:
            outcome = "incomplete"
        elif m.get("collision"):
            outcome = "collision"
        elif m.get("success"):
            outcome = "success"
        else:
            outcome = "timeout"

        def num(key, default):
            v = m.get(key)
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                return v.item() if isinstance(v, np.generic) else v
            return default

        reward = num("reward", ep["reward"])
        return {"episode": ep["episode"], "steps": ep["frames"], "last_step": ep["last_step"],
                "reward": float(reward) if math.isfinite(float(reward)) else None,
                "outcome": outcome, "collisions": int(num("collisions", len(ep["crashed"]))),
                "teacher_corrections": int(num("teacher_corrections", ep["corrections"])),
                "t_start_ns": ep["offset"], "t_end_ns": ep["last_ns"],
                "meta": _codec.plain_json(ep["meta"])}

    def _close_episode(self, summary: dict, end_ns: int) -> None:
        f = self._file
        f.writer.flush()  # finish the chunk: everything of this episode reaches the file
        f.writer.add_metadata(META_EPISODE, {"episode": str(summary["episode"]),
                                             "json": _codec.dumps(summary).decode()})
        f.fh.flush()
        if self.fsync:
            os.fsync(f.fh.fileno())
        self._t_next = (end_ns // _SEC + 2) * _SEC  # >= 1 s gap, episodes start on whole seconds
        self._ep = None
        self.stats["episodes"] += 1

    def _end_active_incomplete(self) -> None:
        ep = self._ep
        if ep is None or self._file is None:
            self._ep = None
            return
        self._close_episode(self._summary(ep, None, complete=False), ep["last_ns"])

    def _write(self, topic: str, ns: int, data: bytes, seq: int = 0) -> None:
        f = self._file
        f.writer.add_message(f.channels[topic], ns, data, ns, seq)

    def _open_file(self, first_episode: int) -> _OpenFile:
        from mcap.writer import Writer  # see __init__

        self.dir.mkdir(parents=True, exist_ok=True)
        base = f"{self.prefix}_{first_episode:06d}"
        k = 0
        while True:
            stem = base if k == 0 else f"{base}~{k}"
            part = self.dir / (stem + PART_SUFFIX)
            if not (self.dir / (stem + ".mcap")).exists():
                try:
                    fh = open(part, "xb")
                    break
                except FileExistsError:
                    pass
            k += 1
        writer = Writer(fh, chunk_size=self.chunk_size, compression=self.compression)
        writer.start(profile="", library=f"ldpd {__version__} (ldpd.record, mcap-python)")
        channels: dict[str, int] = {}
        for topic, (name, data) in JSON_SCHEMAS.items():
            sid = writer.register_schema(name=name, encoding="jsonschema", data=data)
            channels[topic] = writer.register_channel(topic=topic, message_encoding="json",
                                                      schema_id=sid)
        if self._scene is not None:
            for topic, schema in _Scene.schemas().items():
                sid = writer.register_schema(name=schema.name, encoding=schema.encoding,
                                             data=schema.data)
                channels[topic] = writer.register_channel(topic=topic,
                                                          message_encoding="protobuf",
                                                          schema_id=sid)
        self._file = f = _OpenFile(part, fh, writer, channels, stem)
        ns = self._t_next
        self._write(T_CONFIG, ns, self._cfg_msg)
        self._write(T_ROAD, ns, self._road_msg)
        return f

    def _finish_file(self) -> Path | None:
        f = self._file
        if f is None:
            return None
        self._file = None
        f.writer.add_metadata(META_FILE, {"format_version": str(FORMAT_VERSION),
                                          "episodes": _codec.dumps(f.episodes).decode(),
                                          "complete": "true"})
        f.writer.finish()
        f.fh.flush()
        if self.fsync:
            os.fsync(f.fh.fileno())
        size = f.fh.tell()
        f.fh.close()
        eps = f.episodes
        if not eps:
            name = f.stem
        elif len(eps) == 1:
            name = f"{self.prefix}_{eps[0]:06d}"
        else:
            name = f"{self.prefix}_{eps[0]:06d}-{eps[-1]:06d}"
        final = self.dir / (name + ".mcap")
        k = 0
        while final.exists():
            k += 1
            final = self.dir / (f"{name}~{k}.mcap")
        os.replace(f.part, final)
        if self.fsync:
            dfd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        self.files.append(final)
        self.stats["bytes"] += size
        return final
