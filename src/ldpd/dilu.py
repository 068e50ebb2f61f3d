"""A DiLu-style driver (Wen et al., "DiLu: A Knowledge-Driven Approach to Autonomous Driving with
Large Language Models"): the LLM drives with a memory of past experiences and reflects on its
collisions. ``python -m ldpd.evaluate driver=dilu teacher.model=...`` (Table I's DiLu row).

* **Memory** (``Memory``): experiences ``{description, action, note, kind}``, one JSON line each
  in ``RUN_DIR/dilu_memory.jsonl`` (``dilu.memory=PATH`` starts from a previous run's file).
* **Retrieval**: the ``dilu.k`` experiences whose scenario descriptions are most similar to the
  present one, by TF-IDF cosine over the description's words and numbers (rounded). DiLu
  embeds with a text-embedding model; a TF-IDF needs no model download at run time and ranks
  these generated descriptions (the same template, different numbers) well.
* **Reasoning**: the ReAct planner (``ldpd.teacher.planner``, with its tools and parse rules),
  whose system prompt also lists the retrieved experiences as few-shot examples. No Safety
  Checker: DiLu's decision is its own (``safety.teacher`` is off for this driver).
* **Reflection**: after an episode that ended in a collision, each crashed CAV's last
  decision goes back to the model with the question of what went wrong. The corrected
  decision is written to the memory (``kind: reflection``). After a successful episode,
  ``dilu.successes`` of its decisions, evenly spaced, are written as ``kind: success``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from ldpd.teacher.planner import Planner, system_prompt
from ldpd.vocab import ACTION, ACTION_MASK, ACTIONS, IDLE, TEACHER_ACTION, TEACHER_VALID


@dataclass
class DiLuConfig:
    k: int = 3  # experiences retrieved into each prompt
    memory: Optional[str] = None  # a dilu_memory.jsonl to start from (e.g. a previous run's)
    successes: int = 2  # decisions of a successful episode written back to memory
    reflect: bool = True  # after a collision, ask what went wrong and store the correction


_TOKEN = re.compile(r"[a-z_]+|-?\d+(?:\.\d+)?")


def tokens(text: str) -> list[str]:
    """Words, and numbers rounded to integers (so 20.3 m/s and 20.4 m/s match)."""
    out = []
    for t in _TOKEN.findall(text.lower()):
        if t[0].isdigit() or t[0] == "-":
            t = str(int(round(float(t))))
        out.append(t)
    return out


class Memory:
    """Experiences on disk (JSON lines, appended as they come) with TF-IDF retrieval."""

    def __init__(self, path: Path, initial: Optional[Path] = None):
        self.path = Path(path)
        self.items: list[dict] = []
        for src in [p for p in (initial, self.path) if p is not None]:
            if Path(src).exists():
                for n, line in enumerate(Path(src).read_text().splitlines(), 1):
                    if not line.strip():
                        continue
                    try:
                        item = json.loads(line)
                    except json.JSONDecodeError:
                        item = None
                    if not (isinstance(item, dict) and {"description", "action"} <= item.keys()):
                        raise ValueError(f"{src}:{n}: not a DiLu memory line (JSON with "
                                         "description and action)")
                    self.items.append(item)
            elif src == initial:
                raise FileNotFoundError(f"dilu.memory={str(initial)!r}: no such file")
        if initial is not None and Path(initial).resolve() != self.path.resolve():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text("".join(json.dumps(i) + "\n" for i in self.items))
        self._df: Counter = Counter()
        self._vecs = [self._count(i["description"]) for i in self.items]
        for v in self._vecs:
            self._df.update(v.keys())

    @staticmethod
    def _count(text: str) -> Counter:
        return Counter(tokens(text))

    def add(self, description: str, action: int, note: str, kind: str) -> None:
        item = {"description": description, "action": ACTIONS[int(action)], "note": note,
                "kind": kind}
        self.items.append(item)
        v = self._count(description)
        self._vecs.append(v)
        self._df.update(v.keys())
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:  # never lost: each experience on disk at once
            f.write(json.dumps(item) + "\n")

    def _tfidf(self, v: Counter) -> dict[str, float]:
        n = len(self.items)
        return {t: c * math.log((1 + n) / (1 + self._df.get(t, 0))) + c * 1e-9
                for t, c in v.items()}

    def retrieve(self, text: str, k: int) -> list[dict]:
        """The ``k`` most similar experiences (cosine of TF-IDF vectors), best first."""
        if not self.items or k <= 0:
            return []
        q = self._tfidf(self._count(text))
        qn = math.sqrt(sum(x * x for x in q.values())) or 1.0
        scores = []
        for i, v in enumerate(self._vecs):
            d = self._tfidf(v)
            dot = sum(q[t] * d[t] for t in q.keys() & d.keys())
            dn = math.sqrt(sum(x * x for x in d.values())) or 1.0
            scores.append((dot / (qn * dn), -i))
        best = sorted(range(len(scores)), key=lambda i: scores[i], reverse=True)[:k]
        return [{**self.items[i], "similarity": scores[i][0]} for i in best]


def examples_text(items: list[dict]) -> str:
    if not items:
        return ""
    parts = ["Past driving experiences in similar scenarios (from your memory):"]
    for n, it in enumerate(items, 1):
        desc = " ".join(it["description"].split())[:600]
        parts.append(f"Experience {n} ({it.get('kind', 'success')}): {desc}\n"
                     f"Decision: {it['action']}. {it.get('note', '')}".rstrip())
    return "\n\n".join(parts)


class DiLuPlanner(Planner):
    """The ReAct planner with retrieved experiences in its system prompt."""

    def __init__(self, client, memory: Memory, k: int, **kw):
        super().__init__(client, **kw)
        self.memory, self.k = memory, int(k)

    def messages(self, rec) -> list[dict]:
        shots = examples_text(self.memory.retrieve(rec.text, self.k))
        sys_text = system_prompt(self.tools_enabled) + ("\n\n" + shots if shots else "")
        return [{"role": "system", "content": sys_text}, {"role": "user", "content": rec.text}]


REFLECTION = ("\n\nReflection: in this scenario you chose {action} for CAV #{vid}, and it "
              "collided right after. What went wrong? Think it through, then give the decision "
              "that avoids the collision as your Final Answer.")


class DiLuDriver:
    """The driver ``ldpd.evaluate`` plays episodes with (``act(td, env)``, ``reasoning(b)``,
    and ``end_episode(b, metrics, env)`` when env b's episode ends)."""

    def __init__(self, teacher, cfg: DiLuConfig, run_dir: Path):
        self.teacher, self.cfg = teacher, cfg
        self.memory = Memory(Path(run_dir) / "dilu_memory.jsonl",
                             Path(cfg.memory) if cfg.memory else None)
        old = teacher.planner
        teacher.planner = DiLuPlanner(old.client, self.memory, cfg.k, max_turns=old.max_turns,
                                      use_tools=old.use_tools, enhancer=old.enhancer,
                                      n_step=old.n_step, reason_chars=old.reason_chars,
                                      loose_parse=old.loose_parse,
                                      tools_warn_after=old.tools_warn_after)
        self._reasoning: list[list[str]] = []
        self._history: dict[int, list] = {}  # env -> [(scene, records, actions)] this episode
        self._closed: set[int] = set()
        self.counts = {"reflections": 0, "corrections": 0, "successes_stored": 0}

    def reasoning(self, b: int = 0):
        return self._reasoning[b] if b < len(self._reasoning) else None

    def __call__(self, td, env):
        import torch  # lazy: ldpd.config imports this module for DiLuConfig

        scenes = env.scenes()
        decisions = self.teacher.decide_many(scenes)
        for b, (sc, d) in enumerate(zip(scenes, decisions)):
            if sc.step == 0:  # a new episode in env b
                self._history[b] = []
                self._closed.discard(b)
            if b not in self._closed:
                recs = self.teacher.enhancer.enhance(sc)
                self._history.setdefault(b, []).append((sc, recs, list(d.action)))
        shape = td.get(ACTION_MASK).shape[:-1]
        action = torch.stack([torch.as_tensor(d.action, dtype=torch.int64) for d in decisions])
        valid = torch.stack([torch.as_tensor(d.valid, dtype=torch.bool) for d in decisions])
        action, valid = action.reshape(shape), valid.reshape(shape)
        td.set(ACTION, torch.where(valid, action, torch.full_like(action, IDLE)))
        td.set(TEACHER_ACTION, action)
        td.set(TEACHER_VALID, valid)
        self._reasoning = [list(d.reasoning) for d in decisions]
        return td

    def end_episode(self, b: int, metrics: dict, env) -> None:
        """Write the episode's lessons to memory: reflections on its collisions, or a few of
        its decisions when it succeeded."""
        self._closed.add(b)
        hist = self._history.pop(b, [])
        if not hist:
            return
        if metrics.get("collision"):
            if self.cfg.reflect:
                self._reflect(hist[-1], env.scenes([b])[0])
        elif metrics.get("success") and self.cfg.successes > 0:
            n = min(self.cfg.successes, len(hist))
            for i in sorted({round(j * (len(hist) - 1) / max(n - 1, 1)) for j in range(n)}):
                sc, recs, actions = hist[i]
                for rec in recs[:1]:  # one CAV per stored step: the memory stays diverse
                    self.memory.add(rec.text, actions[rec.slot], "It was safe.", "success")
                    self.counts["successes_stored"] += 1

    def _reflect(self, last, end_scene) -> None:
        sc, recs, actions = last
        crashed_ids = {int(v) for v, c in zip(end_scene.vid, end_scene.crashed) if c}
        asks = [dataclasses.replace(r, text=r.text + REFLECTION.format(
            action=ACTIONS[actions[r.slot]], vid=r.vehicle_id))
            for r in recs if r.vehicle_id in crashed_ids]
        if not asks:
            return
        self.counts["reflections"] += len(asks)
        for rec, res in zip(asks, self.teacher.planner.plan_many([sc], [asks])[0]):
            if res.ok:
                original = rec.text.split("\n\nReflection:")[0]
                self.memory.add(original, int(res.action),
                                f"Corrected after a collision ({ACTIONS[actions[rec.slot]]} "
                                f"crashed): {' '.join(str(res.reason).split())[:300]}",
                                "reflection")
                self.counts["corrections"] += 1

    def stats(self) -> dict:
        return {**self.counts, "memory": len(self.memory.items)}
