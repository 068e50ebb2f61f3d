"""Top-down rendering of recorded episodes from the recorded states alone (no simulator).

Picture (y grows downwards, as in highway-env's own window, so the ramp is below the main road):

* ``camera="follow"`` (default): a ``window`` metres wide view (200 m) that follows the centroid
  of the CAVs (all vehicles when no CAV is left), clamped to the road, over a strip showing the
  whole 520 m road with every vehicle and the view's extent; scale ``width / window`` px/m
  (6.4 px/m at 1280 px: a 5 m car is 32 px long).
* ``camera="full"``: the whole road in one image, ``width / road length`` px/m (2.4 px/m at
  1280 px), no overview strip.

Under the road a text panel gives the episode, step, time, and per agent slot the action name
and, on steps where the teacher is active, its advice with the Safety Checker's corrected flag
(``*``). Lanes are drawn as strips of their width (forbidden lanes tinted), vehicles as rotated
rectangles: CAV blue, HV grey, crashed red; their agent slot is written on CAVs.

Image sizes are multiples of 16 (what H.264 wants) and the same for every frame of an episode.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ldpd.vocab import action_name

from .errors import RecordError

# Pillow and imageio-ffmpeg are imported inside the functions that draw or encode: importing
# ldpd.record (and this module's names) stays light, and imageio-ffmpeg is needed for .mp4 only.

CAV_RGB = (40, 110, 230)
HV_RGB = (165, 165, 165)
CRASHED_RGB = (230, 35, 35)
BG_RGB = (96, 140, 84)  # grass
ASPHALT_RGB = (62, 62, 66)
FORBIDDEN_RGB = (92, 66, 62)
EDGE_RGB = (235, 235, 235)
PANEL_RGB = (24, 24, 28)
TEXT_RGB = (235, 235, 235)
WARN_RGB = (255, 170, 60)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # old Pillow without scalable default font
        return ImageFont.load_default()


def _up16(n: float) -> int:
    return int(math.ceil(n / 16.0) * 16)


def _lane_outline(points: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    d = np.gradient(points, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    n[n == 0] = 1.0
    normal = np.stack([-d[:, 1], d[:, 0]], 1) / n
    return points + normal * (width / 2), points - normal * (width / 2)


def _action_name(a: Any) -> str:
    try:
        a = int(a)
    except (TypeError, ValueError):
        return str(a)
    return action_name(a)


class Renderer:
    """Renders one episode's frames; builds the road layer once (see module docstring)."""

    def __init__(self, episode: dict, *, width: int = 1280, camera: str = "follow",
                 window: float = 200.0) -> None:
        from PIL import Image, ImageDraw

        if camera not in ("follow", "full"):
            raise RecordError(f"camera must be 'follow' or 'full', got {camera!r}")
        frames = episode.get("frames") or []
        if not frames:
            raise RecordError(f"episode {episode.get('episode')} has no recorded frames")
        self.ep = episode
        self.frames = frames
        self.camera = camera
        self.width = _up16(max(160, int(width)))
        self.font = _font(13)
        self.small = _font(11)
        lanes = []
        for lane in (episode.get("road") or {}).get("lanes", []):
            pts = np.asarray(lane.get("points", []), dtype=float).reshape(-1, 2)
            if len(pts) >= 2:
                lanes.append((pts, float(lane.get("width", 4.0)), bool(lane.get("forbidden"))))
        self.lanes = lanes
        # World extent: the road, widened to the vehicles if they leave it.
        xs, ys = [], []
        for pts, w, _ in lanes:
            xs += [pts[:, 0].min(), pts[:, 0].max()]
            ys += [pts[:, 1].min() - w / 2, pts[:, 1].max() + w / 2]
        for fr in (frames[0], frames[-1]):
            v = fr["vehicles"]
            if len(v["x"]):
                xs += [float(np.min(v["x"])), float(np.max(v["x"]))]
                ys += [float(np.min(v["y"])) - 2, float(np.max(v["y"])) + 2]
        length = float((episode.get("road") or {}).get("length") or 0.0)
        self.x_min = min(xs + [0.0]) - 5.0
        self.x_max = max(xs + [length]) + 5.0
        self.y_min = min(ys) - 3.0 if ys else -10.0
        self.y_max = max(ys) + 3.0 if ys else 10.0
        road_len = self.x_max - self.x_min
        if camera == "follow":
            self.window = min(float(window), road_len)
            self.scale = self.width / self.window
            self.ov_scale = self.width / road_len
            self.ov_h = int(math.ceil((self.y_max - self.y_min) * self.ov_scale)) + 6
        else:
            self.window = road_len
            self.scale = self.width / road_len
            self.ov_scale = 0.0
            self.ov_h = 0
        self.view_h = int(math.ceil((self.y_max - self.y_min) * self.scale))
        n_agents = max((len(f.get("agents", {}).get("vehicle_id", [])) for f in frames), default=0)
        self.cols = max(1, self.width // 300)
        rows = int(math.ceil(n_agents / self.cols)) if n_agents else 0
        self.line_h = 16
        panel = 8 + self.line_h * (2 + rows) + 4
        self.height = _up16(self.ov_h + self.view_h + panel)
        self.panel_y = self.ov_h + self.view_h
        # The road at view scale, once (the follow camera crops it).
        full_w = int(math.ceil(road_len * self.scale))
        self.road_img = Image.new("RGB", (full_w, self.view_h), BG_RGB)
        self._draw_road(ImageDraw.Draw(self.road_img), self.scale, self.x_min, 0, edges=True)
        if self.ov_h:
            self.ov_img = Image.new("RGB", (self.width, self.ov_h), BG_RGB)
            self._draw_road(ImageDraw.Draw(self.ov_img), self.ov_scale, self.x_min, 3,
                            edges=False)

    # world -> pixel
    def _px(self, x, y, scale, x0, top):
        return (x - x0) * scale, top + (y - self.y_min) * scale

    def _draw_road(self, draw, scale, x0, top, edges: bool) -> None:
        for pts, w, forbidden in self.lanes:
            left, right = _lane_outline(pts, w)
            poly = [self._px(x, y, scale, x0, top) for x, y in np.vstack([left, right[::-1]])]
            draw.polygon(poly, fill=FORBIDDEN_RGB if forbidden else ASPHALT_RGB)
        if not edges:
            return
        for pts, w, _ in self.lanes:
            for edge in _lane_outline(pts, w):
                draw.line([self._px(x, y, scale, x0, top) for x, y in edge], fill=EDGE_RGB,
                          width=max(1, int(round(0.15 * scale))))

    def _centre_x(self, v: dict) -> float:
        x = np.asarray(v["x"], dtype=float)
        if not len(x):
            return (self.x_min + self.x_max) / 2
        alive = np.asarray(v.get("alive", np.ones(len(x), bool)), dtype=bool)
        kind = np.asarray(v.get("kind", np.ones(len(x))))
        sel = alive & (kind == 0)
        if not sel.any():
            sel = alive if alive.any() else np.ones(len(x), bool)
        return float(x[sel].mean())

    def index(self, t: int | float) -> int:
        n = len(self.frames)
        if isinstance(t, (bool, np.bool_)):
            raise RecordError(f"frame must be an int index or float seconds, got {t!r}")
        if isinstance(t, (int, np.integer)):
            i = int(t)
            if not -n <= i < n:
                raise RecordError(f"frame {i} out of range: episode {self.ep.get('episode')} "
                                  f"has {n} frames (0..{n - 1})")
            return i % n
        ts = np.array([float(f["t"]) for f in self.frames])
        return int(np.argmin(np.abs(ts - float(t))))

    def render(self, t: int | float) -> np.ndarray:
        from PIL import Image, ImageDraw

        i = self.index(t)
        fr = self.frames[i]
        v = fr["vehicles"]
        img = Image.new("RGB", (self.width, self.height), PANEL_RGB)
        if self.camera == "follow":
            cx = self._centre_x(v)
            x0 = min(max(cx - self.window / 2, self.x_min), self.x_max - self.window)
        else:
            x0 = self.x_min
        off = int(round((x0 - self.x_min) * self.scale))
        img.paste(self.road_img.crop((off, 0, off + self.width, self.view_h)), (0, self.ov_h))
        x0 = self.x_min + off / self.scale  # exactly what was cropped
        draw = ImageDraw.Draw(img)
        agents = fr.get("agents") or {}
        slot_of = {}
        for slot, vid in enumerate(np.asarray(agents.get("vehicle_id", [])).tolist()):
            if vid >= 0:
                slot_of[int(vid)] = slot
        if self.ov_h:
            img.paste(self.ov_img, (0, 0))
            self._draw_vehicles(draw, v, self.ov_scale, self.x_min, 3, slot_of, dots=True)
            a = (x0 - self.x_min) * self.ov_scale
            b = (x0 + self.window - self.x_min) * self.ov_scale
            draw.rectangle([a, 1, min(b, self.width - 1), self.ov_h - 2], outline=(255, 255, 255))
        self._draw_vehicles(draw, v, self.scale, x0, self.ov_h, slot_of, dots=False)
        self._draw_text(draw, fr, i)
        return np.asarray(img, dtype=np.uint8)

    def _draw_vehicles(self, draw, v, scale, x0, top, slot_of, dots: bool) -> None:
        n = len(v["x"])
        xs = np.asarray(v["x"], dtype=float).tolist()
        ys = np.asarray(v["y"], dtype=float).tolist()
        hs = np.asarray(v.get("heading", np.zeros(n)), dtype=float).tolist()
        ls = np.asarray(v.get("length", np.full(n, 5.0)), dtype=float).tolist()
        ws = np.asarray(v.get("width", np.full(n, 2.0)), dtype=float).tolist()
        kind = np.asarray(v.get("kind", np.ones(n))).tolist()
        alive = np.asarray(v.get("alive", np.ones(n, bool))).tolist()
        crashed = np.asarray(v.get("crashed", np.zeros(n, bool))).tolist()
        ids = np.asarray(v.get("id", np.arange(n))).tolist()
        for k in range(n):
            if not alive[k]:
                continue
            col = CRASHED_RGB if crashed[k] else (CAV_RGB if kind[k] == 0 else HV_RGB)
            px, py = self._px(xs[k], ys[k], scale, x0, top)
            if dots:
                r = max(1.5, 0.5 * ls[k] * scale)
                draw.rectangle([px - r, py - 1.5, px + r, py + 1.5], fill=col)
                continue
            if px < -60 or px > self.width + 60:
                continue
            c, s = math.cos(hs[k]), math.sin(hs[k])
            hl, hw = ls[k] / 2 * scale, ws[k] / 2 * scale
            corners = [(px + c * dx - s * dy, py + s * dx + c * dy)
                       for dx, dy in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))]
            draw.polygon(corners, fill=col, outline=(20, 20, 20))
            # windscreen mark at the front
            fx, fy = px + c * hl * 0.55, py + s * hl * 0.55
            draw.line([(fx - s * hw * 0.8, fy + c * hw * 0.8), (fx + s * hw * 0.8,
                                                                fy - c * hw * 0.8)],
                      fill=(20, 20, 20), width=max(1, int(scale * 0.25)))
            slot = slot_of.get(int(ids[k]))
            if slot is not None and scale >= 4:
                draw.text((px, py), str(slot), fill=(255, 255, 255), font=self.small,
                          anchor="mm")

    def _draw_text(self, draw, fr: dict, i: int) -> None:
        ep = self.ep
        meta = ep.get("meta") or {}
        y = self.panel_y + 6
        t = fr.get("t", 0.0)
        head = (f"episode {ep.get('episode')}   step {fr.get('step')}   t = {float(t):6.2f} s   "
                f"frame {i + 1}/{len(self.frames)}")
        bits = [str(meta[k]) for k in ("phase",) if k in meta]
        bits += [f"{k} {meta[k]}" for k in ("seed", "scenario", "density") if k in meta]
        if "n_cav" in meta or "n_hv" in meta:
            bits.append(f"{meta.get('n_cav', '?')} CAV + {meta.get('n_hv', '?')} HV")
        if bits:
            head += "   [" + ", ".join(bits) + "]"
        draw.text((8, y), head, fill=TEXT_RGB, font=self.font)
        y += self.line_h
        v = fr["vehicles"]
        crashed = np.asarray(v.get("crashed", np.zeros(len(v["x"]), bool)), dtype=bool)
        status = f"CAVs blue, HVs grey, crashed red   crashed now: {int(crashed.sum())}"
        if i == len(self.frames) - 1 and ep.get("metrics") is not None:
            m = ep["metrics"]
            outcome = ("collision" if m.get("collision") else
                       "success" if m.get("success") else "timeout")
            status += f"   episode outcome: {outcome}"
        elif i == len(self.frames) - 1 and not ep.get("complete", True):
            status += "   episode cut here (incomplete recording)"
        draw.text((8, y), status, fill=TEXT_RGB, font=self.font)
        y += self.line_h
        agents = fr.get("agents") or {}
        teacher = fr.get("teacher")
        vids = np.asarray(agents.get("vehicle_id", [])).tolist()
        acts = np.asarray(agents.get("action", [])).tolist()
        t_acts = np.asarray(teacher.get("action", [])).tolist() if teacher else []
        t_cor = np.asarray(teacher.get("corrected", []), dtype=bool).tolist() if teacher else []
        col_w = self.width // self.cols
        for slot, vid in enumerate(vids):
            r, c = divmod(slot, self.cols)
            x = 8 + c * col_w
            yy = y + r * self.line_h
            if vid < 0:
                draw.text((x, yy), f"a{slot}  (empty slot)", fill=(120, 120, 120),
                          font=self.font)
                continue
            txt = f"a{slot} v{vid}: {_action_name(acts[slot]) if slot < len(acts) else '-'}"
            fill = TEXT_RGB
            if slot < len(t_acts):
                cor = slot < len(t_cor) and t_cor[slot]
                txt += f"  | teacher {_action_name(t_acts[slot])}"
                if cor:
                    txt += " * corrected"
                    fill = WARN_RGB
            draw.text((x, yy), txt, fill=fill, font=self.font)


def render_frame(episode: dict, t: int | float = 0, *, width: int = 1280,
                 camera: str = "follow", window: float = 200.0) -> np.ndarray:
    """One frame as an ``H x W x 3`` uint8 array.

    ``t`` is a frame index when an int (negative counts from the end) or a time in seconds when
    a float (the frame nearest that sim time). ``episode`` is :func:`ldpd.record.load_episode`'s
    dict (or any dict with ``road``, ``frames`` and optionally ``meta``/``metrics``).
    """
    return Renderer(episode, width=width, camera=camera, window=window).render(t)


def write_frame(episode: dict, out_path: str | os.PathLike, t: int | float = -1, **kw) -> Path:
    """Write one frame (default: the last) as an image (.png, or any format Pillow writes)."""
    from PIL import Image

    out = Path(out_path)
    Image.fromarray(render_frame(episode, t, **kw)).save(out)
    return out


def write_video(episode: dict, out_path: str | os.PathLike, fps: float = 5, *,
                frame: int | float | None = None, width: int = 1280, camera: str = "follow",
                window: float = 200.0) -> Path:
    """Write every frame of the episode as .mp4 (H.264 via imageio-ffmpeg) or .gif (Pillow),
    one video frame per recorded step; ``.png`` writes the single frame ``frame`` (default
    the last)."""
    out = Path(out_path)
    ext = out.suffix.lower()
    if ext not in (".mp4", ".gif", ".png"):
        raise RecordError(f"{out}: unsupported output type {ext or '(none)'}; "
                          "use .mp4, .gif or .png")
    if fps <= 0:
        raise RecordError(f"fps must be > 0, got {fps}")
    r = Renderer(episode, width=width, camera=camera, window=window)
    if ext == ".png":
        from PIL import Image

        Image.fromarray(r.render(-1 if frame is None else frame)).save(out)
        return out
    if out.parent and not out.parent.exists():
        raise RecordError(f"{out.parent}: no such directory")
    n = len(r.frames)
    if ext == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(r.render(i)) for i in range(n)]
        imgs[0].save(out, save_all=True, append_images=imgs[1:], loop=0,
                     duration=max(20, int(round(1000 / fps))), optimize=False, disposal=1)
        return out
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(str(out), (r.width, r.height), fps=fps, codec="libx264",
                                    pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=7,
                                    macro_block_size=16,
                                    output_params=["-frames:v", str(n)])
    w.send(None)
    try:
        for i in range(n):
            w.send(np.ascontiguousarray(r.render(i)))
    finally:
        w.close()
    return out
