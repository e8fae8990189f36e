"""The logic behind `opengaff view`: a trained scene rendered from a browser camera, with a text query on top.

The browser side is viser (the 3DGS ecosystem's viewer); this module holds what can be tested without one:
- camera conversion between viser's camera (OpenCV axes: `wxyz` = R_world_camera, `position` = centre,
  vertical `fov`) and our world-to-camera matrix + pinhole intrinsics;
- one frame for each display mode (RGB, relevancy heatmap over RGB, selected Gaussians highlighted), all through
  `SceneQuerier` (the same functions as `query`/`ask`: cached per-Gaussian LD codes, the no-match rule, the PLY
  writer);
- the query state, which re-encodes the text only when it changes;
- a latest-only slot, so camera updates that arrive while a frame renders replace each other (stale frames are
  dropped, never queued).
`serve()` wires these to a viser server; it is the only part that imports viser.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.core.errors import OpenGaffError

MODES = ("RGB", "Relevancy heatmap", "Selected Gaussians")
CPU_MAX_SIDE = 320  # the CPU rasterizer renders at most this many pixels along the long side (stated on the page)
GPU_MAX_SIDE = 1920


class ViewError(OpenGaffError):
    """A bad `view` invocation (missing scene, stage not run, busy port): one line, exit code 2."""

    exit_code = 2


# ------------------------------------------------------------------------------------------ cameras
@dataclass(frozen=True)
class ViserCamera:
    """The part of viser's camera state a frame depends on (OpenCV axes, as viser documents)."""

    wxyz: np.ndarray  # [4] R_world_camera as a unit quaternion
    position: np.ndarray  # [3] camera centre in world coordinates
    fov: float  # vertical field of view, radians
    width: int  # canvas pixels
    height: int


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z], np.float64)


def _rot(wxyz: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    w, x, y, z = np.asarray(wxyz, np.float64)
    return Rotation.from_quat([x, y, z, w]).as_matrix()  # [3, 3]


def intrinsics(fov: float, width: int, height: int) -> np.ndarray:
    """Pinhole K [3, 3] of square pixels, principal point at the centre, for a vertical fov."""
    f = 0.5 * height / math.tan(0.5 * fov)
    return np.array([[f, 0, 0.5 * width], [0, f, 0.5 * height], [0, 0, 1]], np.float32)


def camera_to_view(cam: ViserCamera, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """viser camera -> (w2c [4, 4], K [3, 3]) float32 for a render of width x height (the canvas' aspect)."""
    R = _rot(cam.wxyz)  # camera-to-world rotation [3, 3]
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ np.asarray(cam.position, np.float64)
    return w2c.astype(np.float32), intrinsics(cam.fov, width, height)


def view_to_camera(w2c: np.ndarray, K: np.ndarray, width: int, height: int) -> ViserCamera:
    """A stored view (w2c [4, 4], K [3, 3] of a width x height image) as a viser camera (vertical fov from fy)."""
    R = np.asarray(w2c, np.float64)[:3, :3].T
    pos = -R @ np.asarray(w2c, np.float64)[:3, 3]
    fov = 2.0 * math.atan(0.5 * height / float(K[1, 1]))
    return ViserCamera(_quat_wxyz(R), pos, fov, int(width), int(height))


def world_up(w2cs: np.ndarray) -> np.ndarray:
    """The orbit axis: the direction most perpendicular to every view's right axis (no-roll cameras of a
    capture share it), signed like the cameras' mean up (-y in OpenCV axes). w2cs [V, 4, 4] -> unit [3]."""
    right = np.asarray(w2cs, np.float64)[:, 0, :3]  # [V, 3]: row 0 of R_cw = camera x axis in world
    up_mean = -np.asarray(w2cs, np.float64)[:, 1, :3].mean(0)  # [3]
    if len(right) < 2:
        return up_mean / max(np.linalg.norm(up_mean), 1e-12)
    u = np.linalg.svd(right)[2][-1]
    return u if u @ up_mean >= 0 else -u


def start_pose(w2c: np.ndarray, up: np.ndarray, center: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, look_at, up_direction) that viser's orbit controls resolve back to exactly this view: the up
    vector is projected perpendicular to the view's right axis, look_at is on the optical axis at the depth of
    the scene centre."""
    R = np.asarray(w2c, np.float64)[:3, :3].T
    pos = -R @ np.asarray(w2c, np.float64)[:3, 3]
    x, z = R[:, 0], R[:, 2]
    u = up - (up @ x) * x
    if np.linalg.norm(u) < 1e-6 or u @ -R[:, 1] <= 0:
        u = -R[:, 1]
    depth = max(float((np.asarray(center) - pos) @ z), 1e-2)
    return pos, pos + depth * z, u / np.linalg.norm(u)


def render_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """The canvas' size scaled so its long side is at most max_side (aspect kept)."""
    width, height = max(int(width), 1), max(int(height), 1)
    s = min(1.0, max_side / max(width, height))
    return max(1, round(width * s)), max(1, round(height * s))


# ------------------------------------------------------------------------------------------ the query
@dataclass(frozen=True)
class Answer:
    """The current query's 3D answer (the one no-match rule of `ask` and the metrics)."""

    text: str
    matched: bool
    n_selected: int
    n_gaussians: int
    level: int  # index of the level the heatmap shows: the fixed one, or the 3D selection's (auto)
    level_name: str
    max_relevancy: float  # best candidate Gaussian relevancy on that level
    selected: torch.Tensor  # bool [N]
    pos: torch.Tensor  # [1, D] the text's unit embedding (kept with the answer: a frame reads one consistent pair)

    def status(self, no_match: float) -> str:
        if not self.matched:
            return (f"**no match** for '{self.text}' (best Gaussian relevancy {self.max_relevancy:.3f} <= "
                    f"{no_match})")
        return (f"'{self.text}': {self.n_selected} of {self.n_gaussians} Gaussians selected (level "
                f"{self.level_name}, best relevancy {self.max_relevancy:.3f})")


class QueryState:
    """Text, level and threshold of the query. The text encoder runs only when the text changes; the selection
    reruns when anything changes."""

    def __init__(self, sq, levels: list[str]):
        self.sq, self.levels = sq, list(levels)
        base = sq.cfg.selection
        self.threshold_name = "gap" if base.rule == "gap" else "tau"
        if base.level is not None and base.level >= len(self.levels):
            raise ValueError(f"Selection3DConfig.level {base.level} but only {len(self.levels)} levels")
        level = "auto" if base.level is None else self.levels[base.level]  # query.selection.level starts the control
        self.text, self.level, self.threshold = "", level, float(getattr(base, self.threshold_name))
        self.n_encodes = 0
        self._pos: torch.Tensor | None = None  # [1, D] unit text embedding of self.text
        self.answer: Answer | None = None
        self._lock = threading.Lock()  # viser runs control callbacks on a thread pool

    def update(self, text: str | None = None, level: str | None = None, threshold: float | None = None) -> bool:
        """Apply the controls' values; -> whether the answer changed (a frame must be redrawn)."""
        with self._lock:
            return self._update(text, level, threshold)

    def _update(self, text: str | None, level: str | None, threshold: float | None) -> bool:
        text = self.text if text is None else text.strip()
        level = self.level if level is None else level
        threshold = self.threshold if threshold is None else float(threshold)
        if level != "auto" and level not in self.levels:
            raise ValueError(f"level {level!r} is not one of auto, {', '.join(self.levels)}")
        if (text, level, threshold) == (self.text, self.level, self.threshold) and (self.answer or not text):
            return False
        if text != self.text or (text and self._pos is None):
            self._pos = self.sq.encode([text]) if text else None  # [1, D]
            self.n_encodes += bool(text)
        self.text, self.level, self.threshold = text, level, threshold
        self.answer = self._answer() if text else None
        return True

    def selection_config(self):
        base = self.sq.cfg.selection
        lv = None if self.level == "auto" else self.levels.index(self.level)
        return dataclasses.replace(base, level=lv, **{self.threshold_name: self.threshold})

    def _answer(self) -> Answer:
        sel = self.sq.select(self._pos, self.selection_config())
        li = int(sel.level[0])
        chosen = sel.selected[0]
        return Answer(self.text, bool(sel.matched[0]), int(chosen.sum()), int(chosen.numel()), li, self.levels[li],
                      float(sel.max_relevancy[0]), chosen, self._pos)


# ------------------------------------------------------------------------------------------ frames
class ViewerCore:
    """One trained scene and its query, rendered into frames. Thread-safe: one frame at a time."""

    def __init__(self, sq, levels: list[str], device, max_side: int | None = None):
        self.sq, self.device = sq, torch.device(device)
        self.query = QueryState(sq, levels)
        self.max_side = max_side or (GPU_MAX_SIDE if self.device.type == "cuda" else CPU_MAX_SIDE)
        self.lock = threading.Lock()
        self.last_ms = float("nan")
        # the last pose's RGB frame and LD maps: a new text, level or threshold at the same pose reuses them
        self._pose: dict = {}

    @property
    def reduced(self) -> bool:
        return self.device.type != "cuda"

    @torch.no_grad()
    def frame(self, mode: str, w2c: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """uint8 [H, W, 3] of `mode` from w2c [4, 4], K [3, 3]. Without a query every mode shows RGB."""
        from pipeline.core.viz import heatmap_overlay, mask_overlay

        if mode not in MODES:
            raise ValueError(f"display mode {mode!r} is not one of {MODES}")
        with self.lock:
            t0 = time.perf_counter()
            Kv = torch.as_tensor(K, dtype=torch.float32, device=self.device)[None]  # [1, 3, 3]
            vm = torch.as_tensor(w2c, dtype=torch.float32, device=self.device)[None]  # [1, 4, 4]
            sq, ans = self.sq, self.query.answer
            key = (np.asarray(w2c, np.float32).tobytes(), np.asarray(K, np.float32).tobytes(), width, height)
            if self._pose.get("key") != key:  # a new pose: the text-independent renders are redone
                self._pose = {"key": key}
            if "rgb" not in self._pose:
                self._pose["rgb"] = sq.rgb(Kv, vm, width, height)  # [H, W, 3] uint8
            rgb = self._pose["rgb"]
            if ans is None or mode == "RGB":
                out = rgb
            elif mode == "Relevancy heatmap":
                if "ld" not in self._pose:
                    self._pose["ld"] = sq.ld_maps(Kv, vm, width, height)  # [L, H, W, d]
                r = sq.relevancy(self._pose["ld"], ans.pos, ans.level)[0, 0]  # [H, W]
                out = heatmap_overlay(rgb, r.cpu().numpy(), vmin=0.0, vmax=1.0)
            else:
                m = sq.mask(ans.selected, Kv, vm, width, height).cpu().numpy()  # bool [H, W]
                out = mask_overlay(rgb, m)
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            self.last_ms = 1e3 * (time.perf_counter() - t0)
            return out

    def camera_frame(self, mode: str, cam: ViserCamera) -> np.ndarray:
        W, H = render_size(cam.width, cam.height, self.max_side)
        w2c, K = camera_to_view(cam, W, H)
        return self.frame(mode, w2c, K, W, H)

    def export_ply(self, path: Path) -> int:
        """The current selection (empty without a query or on no match) through `ask`'s writer -> its size."""
        ans = self.query.answer
        sel = ans.selected if ans is not None else torch.zeros(len(self.sq.g["means"]), dtype=torch.bool)
        from pipeline.scene.ply import write_selected_gaussians

        return write_selected_gaussians(path, self.sq.g, sel)


class LatestSlot:
    """A one-item mailbox: put() replaces what has not been taken yet (counted in `dropped`), so a renderer
    slower than the camera draws only the newest pose."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item = None
        self.closed = False
        self.dropped = 0

    def put(self, item) -> None:
        with self._cond:
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify()

    def take(self, timeout: float | None = None):
        """The newest item (None on close or timeout)."""
        with self._cond:
            self._cond.wait_for(lambda: self._item is not None or self.closed, timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


# ------------------------------------------------------------------------------------------ loading
@dataclass
class LoadedScene:
    core: ViewerCore
    start: np.ndarray  # w2c [4, 4] of the first eval view
    start_K: np.ndarray  # [3, 3] at the imported size
    size: tuple[int, int]  # (W, H) of the imported views
    up: np.ndarray  # [3]
    center: np.ndarray  # [3]
    start_name: str


def load_scene(paths, cfg, embed, seed: int, device) -> LoadedScene:
    """The trained scene behind the viewer; a missing scene or stage is a ViewError naming it."""
    from pipeline.core.schemas import VIEWS
    from pipeline.core.store import open_store
    from pipeline.models.trained import load_decoders, load_stage1
    from pipeline.preprocess.embedding import make_text_encoder
    from pipeline.query.answer import SceneQuerier

    for name, stage in (("views", "import"), ("stage1", "stage1"), ("stage2", "stage2")):
        p = paths.store(name)
        if not (p / "zarr.json").is_file():
            raise ViewError(f"{p}: store not found; run `opengaff {stage} {paths.scene}` (or `dvc repro`) first")
    try:
        views = open_store(paths.store("views"), VIEWS)
        model = load_stage1(paths.store("stage1"), device)
        levels, decoders, _ = load_decoders(paths.store("stage2"), device)
        sq = SceneQuerier(model, decoders, make_text_encoder(embed, seed, device), cfg, device)
    except ViewError:
        raise
    except OpenGaffError as e:
        raise ViewError(str(e)) from None
    ev = np.flatnonzero(views["eval"])
    v = int(ev[0]) if len(ev) else 0
    w2cs = np.asarray(views["w2c"])
    center = model.gaussians["means"].detach().float().cpu().numpy().mean(0)
    return LoadedScene(ViewerCore(sq, levels, device), w2cs[v], np.asarray(views["K"][v]),
                       (views.sizes["W"], views.sizes["H"]), world_up(w2cs), center, views.names("names")[v])


def check_port(host: str, port: int) -> None:
    """Fail early on a port in use (viser would silently move to the next free one)."""
    if not 0 < port < 65536:
        raise ViewError(f"--port: {port} is not a TCP port (1-65535)")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, port))
    except OSError as e:
        raise ViewError(f"--port: {host}:{port} is not available ({e.strerror or e})") from None


# ------------------------------------------------------------------------------------------ the server
def serve(scene: LoadedScene, host: str, port: int, title: str, stop: threading.Event | None = None) -> None:
    """Serve the viewer with viser until interrupted (or `stop` is set)."""
    import viser

    core = scene.core
    check_port(host, port)
    server = viser.ViserServer(host=host, port=port, label=f"OpenGaFF: {title}", verbose=False)
    if server.get_port() != port:  # lost a race for the port after check_port
        server.stop()
        raise ViewError(f"--port: {host}:{port} is not available")
    pos, look, up = start_pose(scene.start, scene.up, scene.center)
    W0, H0 = scene.size
    start_cam = view_to_camera(scene.start, scene.start_K, W0, H0)
    server.initial_camera.position, server.initial_camera.look_at = tuple(pos), tuple(look)
    server.initial_camera.up = tuple(up)
    server.initial_camera.fov = start_cam.fov
    server.scene.set_up_direction(tuple(up))

    gui = server.gui
    gui.add_markdown(f"**OpenGaFF** — `{title}`, starting at eval view {scene.start_name}")
    if core.reduced:
        gui.add_markdown(f"CPU: rendering at reduced resolution (long side {core.max_side} px)")
    text = gui.add_text("Query", "", hint="free text, e.g. white plate")
    mode = gui.add_dropdown("Display", MODES, initial_value=MODES[1])
    levels = gui.add_dropdown("Level", ("auto", *core.query.levels), initial_value=core.query.level)
    thr = gui.add_slider(f"Threshold ({core.query.threshold_name})", 0.01, 0.99, 0.01,
                         initial_value=round(core.query.threshold, 2))
    status = gui.add_markdown("type a query")
    export = gui.add_button("Export selected PLY")
    timing = gui.add_markdown("")
    no_match = core.sq.cfg.selection.no_match
    clients: dict[int, tuple[LatestSlot, list]] = {}
    frames = [0]

    def redraw_all() -> None:
        for slot, last in list(clients.values()):
            if last:
                slot.put(last[0])

    def on_query(_=None) -> None:
        try:
            changed = core.query.update(text.value, levels.value, thr.value)
        except Exception as e:  # a bad control value must not kill the server
            status.content = f"error: {e}"
            return
        if changed:
            a = core.query.answer
            status.content = a.status(no_match) if a is not None else "type a query"
        redraw_all()

    for h in (text, levels, thr):
        h.on_update(on_query)
    mode.on_update(lambda _: redraw_all())

    @export.on_click
    def _(event) -> None:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "selected.ply"
            n = core.export_ply(p)
            name = f"{title}_{(core.query.text or 'empty').replace(' ', '_')}.ply"
            event.client.send_file_download(name, p.read_bytes())
        event.client.add_notification(title="PLY exported", body=f"{n} Gaussians in {name}", auto_close_seconds=5)

    def render_loop(client, slot: LatestSlot) -> None:
        while True:
            cam = slot.take()
            if cam is None:
                return
            try:
                img = core.camera_frame(mode.value, cam)
                client.scene.set_background_image(img, format="jpeg", jpeg_quality=90)
                W, H = img.shape[1], img.shape[0]
                frames[0] += 1
                timing.content = (f"frame #{frames[0]} {W}×{H}: {core.last_ms:.0f} ms ({core.device.type}); "
                                  f"{slot.dropped} stale poses dropped")
            except Exception as e:  # a failed frame is reported on the page; the next pose tries again
                timing.content = f"render error: {type(e).__name__}: {e}"

    @server.on_client_connect
    def _(client) -> None:
        slot, last = LatestSlot(), []
        clients[client.client_id] = (slot, last)

        @client.camera.on_update
        def _(cam) -> None:
            c = ViserCamera(np.array(cam.wxyz), np.array(cam.position), float(cam.fov), int(cam.image_width),
                            int(cam.image_height))
            last[:] = [c]
            slot.put(c)

        threading.Thread(target=render_loop, args=(client, slot), daemon=True).start()

    @server.on_client_disconnect
    def _(client) -> None:
        entry = clients.pop(client.client_id, None)
        if entry:
            entry[0].close()

    shown = "localhost" if host in ("127.0.0.1", "localhost", "::1") else host
    print(f"opengaff view {title}: http://{shown}:{port}  (Ctrl-C to stop)", flush=True)
    try:
        while not (stop is not None and stop.is_set()):
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        for slot, _ in clients.values():
            slot.close()
        server.stop()
