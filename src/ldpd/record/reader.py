"""Read recorded runs back: list episodes, load one as numpy frames, recover a cut file.

Finished files (``*.mcap``) are read through their index (summary, metadata records);
``*.mcap.part`` files, left by a process that was killed, are read front to back with mcap's
stream reader, which keeps every chunk that reached the disk and stops at the first cut record.
A frame counts only once its ``/vehicles`` message (written last for each step) is there.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterator

from . import _codec
from ._format import (FORMAT_VERSION, MAGIC, META_EPISODE, META_FILE, PART_SUFFIX,
                      READABLE_VERSIONS, RECOVERED_SUFFIX, T_AGENTS, T_CONFIG, T_EP_METRICS,
                      T_EP_START, T_EXTRA, T_ROAD, T_TEACHER, T_VEHICLES, episode_range_from_name)
from .errors import RecordError

# mcap is imported inside the functions that read or write files, as everything heavy in ldpd
# (ldpd/__init__.py): importing ldpd.record stays light; mcap.writer also loads lz4/zstandard.

OUTCOMES = ("success", "collision", "timeout", "incomplete")
_PART_TOPICS = {T_AGENTS: "agents", T_TEACHER: "teacher", T_EXTRA: "extra"}


@dataclass
class EpisodeInfo:
    """One recorded episode as :func:`list_episodes` reports it (also readable as a dict).

    ``steps`` counts the frames that can be replayed; ``reward`` is the episode metrics'
    ``reward`` when the episode ended, else the sum of the agents' rewards over the recorded
    steps; ``collisions`` is ``metrics["collisions"]`` if given, else the number of distinct
    vehicles seen crashed; ``teacher_corrections`` likewise (else the count of corrected flags).
    """

    file: str
    episode: int
    meta: dict = field(default_factory=dict)
    steps: int = 0
    reward: float | None = None
    outcome: str = "incomplete"
    collisions: int = 0
    teacher_corrections: int = 0
    complete: bool = False
    t_start_ns: int = 0
    t_end_ns: int = 0

    def __getitem__(self, key: str) -> Any:
        try:
            return getattr(self, key)
        except AttributeError:
            raise KeyError(key) from None

    def get(self, key: str, default: Any = None) -> Any:
        return getattr(self, key, default)

    def keys(self):
        return self.to_dict().keys()

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- files
def _check_magic(path: Path, allow_empty: bool) -> bool:
    """True if the file starts as MCAP; False if it is (too) empty and allowed to be."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(MAGIC))
    except IsADirectoryError:
        raise RecordError(f"{path}: is a directory, expected an .mcap file") from None
    except OSError as e:
        raise RecordError(f"{path}: cannot read: {e.strerror or e}") from None
    if len(head) < len(MAGIC) and allow_empty and MAGIC.startswith(head):
        return False
    if not head:
        raise RecordError(f"{path}: empty file, not an MCAP recording")
    if head != MAGIC:
        raise RecordError(f"{path}: not an MCAP file (bad magic bytes)")
    return True


def check_version(path: Path, version: Any) -> None:
    """Raise a RecordError unless ``version`` (a file's format version) is one this reader reads;
    ``None`` (not recorded) passes."""
    if version is None:
        return
    try:
        v = int(version)
    except (TypeError, ValueError):
        raise RecordError(f"{path}: unreadable recording format version {version!r}") from None
    if v not in READABLE_VERSIONS:
        raise RecordError(f"{path}: recording format version {v}; this ldpd reads versions "
                          f"{', '.join(map(str, READABLE_VERSIONS))} (a newer ldpd wrote it)")


def _is_part(path: Path) -> bool:
    return path.name.endswith(PART_SUFFIX)


def _stem(path: Path) -> str:
    name = path.name
    for suf in (RECOVERED_SUFFIX, PART_SUFFIX, ".mcap"):
        if name.endswith(suf):
            return name[: -len(suf)]
    return name


def resolve_files(path: str | os.PathLike) -> list[Path]:
    """The recording files a path names: one file, or a run dir's ``mcap/`` (or an mcap dir)."""
    p = Path(path)
    if not p.exists():
        raise RecordError(f"{p}: no such file or directory")
    if p.is_file():
        return [p]
    d = p / "mcap" if (p / "mcap").is_dir() else p
    files = [f for f in d.iterdir() if f.is_file() and (f.name.endswith(".mcap")
                                                          or f.name.endswith(PART_SUFFIX))]
    if not files:
        raise RecordError(f"{p}: no .mcap or .mcap.part files (expected a run dir with mcap/ "
                          "or an .mcap file)")
    # One copy per stem: a finished X.mcap wins over X.recovered.mcap, which wins over
    # X.mcap.part (what `recover` leaves next to its input).
    finished = {_stem(f) for f in files
                if f.name.endswith(".mcap") and not f.name.endswith(RECOVERED_SUFFIX)}
    recovered = {_stem(f) for f in files if f.name.endswith(RECOVERED_SUFFIX)}
    files = [f for f in files
             if not (_is_part(f) and (_stem(f) in recovered or _stem(f) in finished))
             and not (f.name.endswith(RECOVERED_SUFFIX) and _stem(f) in finished)]

    def key(f: Path):
        r = episode_range_from_name(f.name)
        return (0, r[0], f.name) if r else (1, 0, f.name)

    return sorted(files, key=key)


class _Tolerant:
    """Iterate an MCAP file's records front to back, stopping quietly where it was cut."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.truncated = False
        self.finished = False
        self.error: str | None = None

    def records(self) -> Iterator[Any]:
        from mcap.records import Footer
        from mcap.stream_reader import StreamReader

        size = self.path.stat().st_size
        with open(self.path, "rb") as fh:
            reader = StreamReader(fh, record_size_limit=max(size, 1024))
            it = reader.records
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    break
                except Exception as e:  # a cut (or torn) record ends the readable part
                    self.truncated = True
                    self.error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                    break
                if isinstance(rec, Footer):
                    self.finished = True
                yield rec


class _Scan:
    """Builds EpisodeInfo for each episode from a file's messages (no index needed)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.eps: dict[int, dict] = {}
        self.order: list[int] = []
        self.metadata: dict[int, dict] = {}
        self.file_meta: dict | None = None
        self.version: int | None = None  # the format version, from /run/config

    def _ep(self, e: int, ns: int) -> dict:
        ep = self.eps.get(e)
        if ep is None:
            ep = self.eps[e] = {"meta": {}, "frames": 0, "acc": None, "summary": None,
                                "start_ns": ns, "end_ns": ns, "metrics": None}
            self.order.append(e)
        return ep

    def message(self, topic: str, msg) -> None:
        if topic == T_VEHICLES:
            d = _codec.loads(msg.data)
            ep = self._ep(int(d["episode"]), msg.log_time)
            ep["frames"] = max(ep["frames"], int(d["frame"]) + 1)
            ep["acc"] = _frame_scalar(d, "_acc")  # in _top when the reward was not finite
            ep["end_ns"] = max(ep["end_ns"], msg.log_time)
        elif topic == T_CONFIG:
            d = _codec.loads(msg.data)
            if self.version is None and d.get("format_version") is not None:
                check_version(self.path, d["format_version"])
                self.version = int(d["format_version"])
        elif topic == T_EP_START:
            d = _codec.loads(msg.data)
            ep = self._ep(int(d["episode"]), msg.log_time)
            ep["meta"] = _codec.decode(d.get("meta", {}), d.get("_spec", 0))
            ep["start_ns"] = msg.log_time
        elif topic == T_EP_METRICS:
            d = _codec.loads(msg.data)
            ep = self._ep(int(d["episode"]), msg.log_time)
            ep["summary"] = d.get("summary") or {}
            ep["metrics"] = _codec.decode(d.get("metrics", {}), d.get("_spec", 0))
            ep["end_ns"] = max(ep["end_ns"], msg.log_time)

    def metadata_record(self, rec) -> None:
        if rec.name == META_EPISODE:
            s = _codec.loads(rec.metadata["json"])
            self.metadata[int(s["episode"])] = s
        elif rec.name == META_FILE:
            self.file_meta = dict(rec.metadata)

    def infos(self) -> list[EpisodeInfo]:
        out = []
        for e in self.order:
            ep = self.eps[e]
            s = ep["summary"]
            if s is not None:
                out.append(_info_from_summary(self.path, s, True, ep["meta"]))
                continue
            acc = ep["acc"] or [0.0, 0, 0]
            reward = float(acc[0]) if acc[0] is not None else None
            out.append(EpisodeInfo(
                file=str(self.path), episode=e, meta=ep["meta"], steps=ep["frames"],
                reward=reward if reward is not None and math.isfinite(reward) else None,
                outcome="incomplete",
                collisions=int(acc[1]), teacher_corrections=int(acc[2]), complete=False,
                t_start_ns=ep["start_ns"], t_end_ns=ep["end_ns"]))
        return out


def _info_from_summary(path: Path, s: dict, complete: bool, meta: dict | None = None
                       ) -> EpisodeInfo:
    outcome = s.get("outcome", "incomplete")
    return EpisodeInfo(
        file=str(path), episode=int(s["episode"]),
        meta=meta if meta is not None else dict(s.get("meta") or {}),
        steps=int(s.get("steps", 0)), reward=s.get("reward"), outcome=outcome,
        collisions=int(s.get("collisions", 0)),
        teacher_corrections=int(s.get("teacher_corrections", 0)),
        complete=outcome != "incomplete", t_start_ns=int(s.get("t_start_ns", 0)),
        t_end_ns=int(s.get("t_end_ns", 0)))


def _scan_file(path: Path) -> tuple[list[EpisodeInfo], _Tolerant]:
    from mcap.records import Channel, Message, Metadata

    tol = _Tolerant(path)
    scan = _Scan(path)
    topics: dict[int, str] = {}
    for rec in tol.records():
        if isinstance(rec, Message):
            topic = topics.get(rec.channel_id)
            if topic in (T_CONFIG, T_VEHICLES, T_EP_START, T_EP_METRICS):
                try:
                    scan.message(topic, rec)
                except RecordError:  # a format this reader does not read
                    raise
                except Exception:  # a malformed message: skip it, keep the rest
                    continue
        elif isinstance(rec, Channel):
            topics[rec.id] = rec.topic
        elif isinstance(rec, Metadata):
            try:
                scan.metadata_record(rec)
            except Exception:
                pass
    return scan.infos(), tol


def _indexed_infos(path: Path) -> list[EpisodeInfo] | None:
    """Episodes from a finished file's metadata records; None when that is not possible."""
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as fh:
            reader = SeekingReader(fh)
            if reader.get_summary() is None:
                return None
            eps = []
            file_meta = None
            for rec in reader.iter_metadata():
                if rec.name == META_EPISODE:
                    eps.append(_codec.loads(rec.metadata["json"]))
                elif rec.name == META_FILE:
                    file_meta = rec.metadata
    except Exception:
        return None
    if file_meta is None:
        return None
    check_version(path, file_meta.get("format_version"))
    out = []
    for s in eps:
        meta = s.get("meta") or {}
        out.append(_info_from_summary(path, s, s.get("outcome") != "incomplete", meta))
    return out


def _file_infos(path: Path, explicit: bool) -> list[EpisodeInfo]:
    if not _check_magic(path, allow_empty=_is_part(path) or not explicit):
        return []
    if not _is_part(path):
        infos = _indexed_infos(path)
        if infos is not None:
            return infos
    infos, _ = _scan_file(path)
    return infos


def list_episodes(path: str | os.PathLike) -> list[EpisodeInfo]:
    """Every recorded episode under ``path`` (run dir, its ``mcap/`` dir, or one file).

    Finished ``*.mcap`` files and ``*.mcap.part`` files of killed runs are both listed; an
    episode whose end was not recorded has ``outcome == "incomplete"`` and the frames that
    reached the disk. In a directory, ``X.mcap.part`` is skipped when ``X.recovered.mcap``
    exists, and files that are not MCAP are skipped with a warning.
    """
    files = resolve_files(path)
    explicit = len(files) == 1 and Path(path).is_file()
    out: list[EpisodeInfo] = []
    for f in files:
        try:
            out.extend(_file_infos(f, explicit))
        except RecordError as e:
            if explicit:
                raise
            warnings.warn(f"skipping {f}: {e}", RuntimeWarning, stacklevel=2)
    return out


def _ranges(nums: list[int]) -> str:
    nums = sorted(set(nums))
    if not nums:
        return "none"
    parts = []
    start = prev = nums[0]
    for n in nums[1:] + [None]:
        if n is not None and n == prev + 1:
            prev = n
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if n is not None:
            start = prev = n
    return ", ".join(parts)


# --------------------------------------------------------------------------- one episode
def _find_episode(path: str | os.PathLike, episode: int) -> EpisodeInfo:
    files = resolve_files(path)
    explicit = len(files) == 1 and Path(path).is_file()
    # File names carry episode ranges: look in the files that may hold it first.
    likely, rest = [], []
    for f in files:
        r = episode_range_from_name(f.name)
        if r is not None and r[0] <= episode and (r[1] is None or episode <= r[1]):
            likely.append(f)
        else:
            rest.append(f)
    seen: list[int] = []
    found: list[EpisodeInfo] = []
    for group in (likely, rest):
        for f in group:
            try:
                infos = _file_infos(f, explicit)
            except RecordError:
                if explicit:
                    raise
                continue
            for info in infos:
                seen.append(info.episode)
                if info.episode == episode:
                    found.append(info)
        if found:
            break
    if not found:
        raise RecordError(f"episode {episode} not found in {path}; episodes there: "
                          f"{_ranges(seen)}")
    if len(found) > 1:
        names = ", ".join(Path(i.file).name for i in found)
        raise RecordError(f"episode {episode} is in {len(found)} files ({names}); "
                          "pass the file instead of the directory")
    return found[0]


def _iter_json(path: Path, info: EpisodeInfo) -> Iterator[tuple[str, int, dict]]:
    """(topic, log_time, decoded JSON) of the file's config/road and the episode's messages."""
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Message

    topics_ep = (T_EP_START, T_EP_METRICS, T_VEHICLES, T_AGENTS, T_TEACHER, T_EXTRA)
    lo, hi = info.t_start_ns, info.t_end_ns + 10_000_000
    if not _is_part(path):
        try:
            with open(path, "rb") as fh:
                reader = SeekingReader(fh)
                summary = reader.get_summary()
                if summary is not None and summary.chunk_indexes:
                    got = []
                    for _, ch, m in reader.iter_messages(topics=[T_CONFIG, T_ROAD],
                                                         log_time_order=False):
                        got.append((ch.topic, m.log_time, _codec.loads(m.data)))
                    for _, ch, m in reader.iter_messages(topics=list(topics_ep),
                                                         starting_at=lo, ending_before=hi,
                                                         log_time_order=False):
                        got.append((ch.topic, m.log_time, _codec.loads(m.data)))
                    yield from got
                    return
        except RecordError:
            raise
        except Exception:
            pass  # fall back to reading front to back
    tol = _Tolerant(path)
    topics: dict[int, str] = {}
    for rec in tol.records():
        if isinstance(rec, Message):
            topic = topics.get(rec.channel_id)
            if topic in (T_CONFIG, T_ROAD) or (topic in topics_ep and lo <= rec.log_time < hi):
                try:
                    yield topic, rec.log_time, _codec.loads(rec.data)
                except Exception:
                    continue
        elif isinstance(rec, Channel):
            topics[rec.id] = rec.topic


def _frame_scalar(msg: dict, key: str) -> Any:
    spec = (msg.get("_top") or {}).get(key, 0)
    return _codec.decode(msg.get(key), spec)


def load_episode(path: str | os.PathLike, episode: int) -> dict:
    """One episode, rebuilt from the recording alone.

    Returns ``{"file", "episode", "config", "road", "meta", "frames", "metrics", "info",
    "complete"}``: ``frames`` is the list of frame dicts as they were given to
    ``RunRecorder.log_step`` (numpy arrays with their dtype and shape, Python lists and
    scalars as such); ``metrics`` is None when the episode's end was not recorded.
    """
    episode = int(episode)
    info = _find_episode(path, episode)
    f = Path(info.file)
    config = road = None
    meta: dict = dict(info.meta)
    metrics = None
    parts: dict[int, dict[str, dict]] = {}
    for topic, _, d in _iter_json(f, info):
        if topic == T_CONFIG:
            if config is None:
                check_version(f, d.get("format_version"))
                config = _codec.decode(d.get("config"), d.get("_spec", 0))
            continue
        if topic == T_ROAD:
            if road is None:
                road = _codec.decode(d.get("road"), d.get("_spec", 0))
            continue
        if d.get("episode") != episode:
            continue
        if topic == T_EP_START:
            meta = _codec.decode(d.get("meta", {}), d.get("_spec", 0))
        elif topic == T_EP_METRICS:
            metrics = _codec.decode(d.get("metrics", {}), d.get("_spec", 0))
        else:
            name = "vehicles" if topic == T_VEHICLES else _PART_TOPICS[topic]
            parts.setdefault(int(d["frame"]), {})[name] = d
    frames = []
    for idx in range(len(parts)):
        p = parts.get(idx)
        if p is None or "vehicles" not in p:
            break
        v = p["vehicles"]
        if any(name not in p for name in v.get("_parts", [])):
            break
        frame: dict[str, Any] = {"step": _frame_scalar(v, "step"), "t": _frame_scalar(v, "t"),
                                 "vehicles": _codec.unpack_fields(v, v["_spec"])}
        for name in ("agents", "teacher"):
            if name in p:
                frame[name] = _codec.unpack_fields(p[name], p[name]["_spec"])
        if "extra" in p:
            x = p["extra"]
            frame.update(_codec.decode(x.get("extra", {}), x.get("_spec", 0)))
        frames.append(frame)
    complete = metrics is not None
    info.steps = len(frames)
    return {"file": str(f), "episode": episode, "config": config or {}, "road": road or {},
            "meta": meta, "frames": frames, "metrics": metrics, "info": info,
            "complete": complete}


# --------------------------------------------------------------------------- recover
def default_recovered_path(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p.with_name(_stem(p) + RECOVERED_SUFFIX)


def recover(path_in: str | os.PathLike, path_out: str | os.PathLike | None = None) -> dict:
    """Rewrite a cut (or any) MCAP file as a finished, indexed one.

    Copies every schema, channel, message and metadata record that can be read, adds the
    per-episode metadata for episodes whose end was lost (marked incomplete) and finishes the
    file with a summary, so ``mcap.reader.make_reader`` and Foxglove open it with an index.
    ``path_out`` defaults to ``<stem>.recovered.mcap`` next to the input. A ``.mcap.part`` that
    is empty (killed before its first bytes reached the disk) gives a finished file with no
    episode. Returns ``{"path", "messages", "episodes", "incomplete", "truncated"}``.
    """
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src = Path(path_in)
    if not src.exists():
        raise RecordError(f"{src}: no such file or directory")
    if src.is_dir():
        raise RecordError(f"{src}: is a directory; recover takes one .mcap or .mcap.part file")
    # A .part a recorder was killed before anything of it reached the disk (empty, or cut in the
    # magic bytes) holds no episode: it recovers to a finished file with none.
    _check_magic(src, allow_empty=_is_part(src))
    dst = Path(path_out) if path_out is not None else default_recovered_path(src)
    if dst.resolve() == src.resolve():
        raise RecordError(f"{dst}: output would overwrite the input")
    if dst.is_dir():
        raise RecordError(f"{dst}: is a directory")
    tmp = dst.with_name(dst.name + ".tmp")
    tol = _Tolerant(src)
    scan = _Scan(src)
    n_msgs = 0
    try:
        with open(tmp, "wb") as fh:
            w = Writer(fh, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="", library="ldpd.record.recover")
            schema_map: dict[int, int] = {}
            chan_map: dict[int, int] = {}
            topics: dict[int, str] = {}
            for rec in tol.records():
                if isinstance(rec, Schema):
                    if rec.id not in schema_map:
                        schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    if rec.id not in chan_map:
                        chan_map[rec.id] = w.register_channel(
                            rec.topic, rec.message_encoding,
                            schema_map.get(rec.schema_id, 0), dict(rec.metadata))
                        topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    cid = chan_map.get(rec.channel_id)
                    if cid is None:
                        continue
                    w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                    n_msgs += 1
                    topic = topics[rec.channel_id]
                    if topic in (T_CONFIG, T_VEHICLES, T_EP_START, T_EP_METRICS):
                        try:
                            scan.message(topic, rec)
                        except RecordError:  # a format this reader does not read
                            raise
                        except Exception:
                            pass
                elif isinstance(rec, Metadata):
                    if rec.name == META_FILE:
                        continue
                    try:
                        scan.metadata_record(rec)
                    except Exception:
                        pass
                    w.add_metadata(rec.name, dict(rec.metadata))
            infos = scan.infos()
            for info in infos:
                if info.episode not in scan.metadata:
                    s = {"episode": info.episode, "steps": info.steps, "last_step": None,
                         "reward": info.reward, "outcome": info.outcome,
                         "collisions": info.collisions,
                         "teacher_corrections": info.teacher_corrections,
                         "t_start_ns": info.t_start_ns, "t_end_ns": info.t_end_ns,
                         "meta": _codec.plain_json(info.meta)}
                    w.add_metadata(META_EPISODE, {"episode": str(info.episode),
                                                  "json": _codec.dumps(s).decode()})
            # the messages are copied as they are: the file keeps its format version
            version = scan.version if scan.version is not None else FORMAT_VERSION
            w.add_metadata(META_FILE, {"format_version": str(version), "recovered": "true",
                                       "episodes": _codec.dumps([i.episode for i in infos]
                                                                ).decode(),
                                       "complete": "true"})
            w.finish()
        os.replace(tmp, dst)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    return {"path": str(dst), "messages": n_msgs, "episodes": len(infos),
            "incomplete": sum(1 for i in infos if not i.complete), "truncated": tol.truncated}
