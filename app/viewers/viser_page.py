"""The viser page of a run folder: why was this pose chosen?

Scene (everything hangs under `/cam`, a frame placed at T_world_cam, so hypotheses and clouds use
their camera-frame coordinates unchanged):
- the scene point cloud in colour, back-projected from depth + RGB;
- the camera frustum with its image;
- the top-k hypotheses as *one* batched mesh (the model's hull, or its mesh when small), one
  instance per hypothesis coloured by score, red (high) to blue (low) - hundreds stay smooth;
  or, switchable, as one concatenated point cloud;
- the selected hypothesis (yellow points), the chosen (refined) pose in the model's own colours,
  the ground truth (green) when known;
- grasp candidates as Franka-hand glyphs (colour = quality) at the estimated pose, the executed
  grasp in magenta;
- the Panda from pybullet_data's URDF (viser's `ViserUrdf`, needs yourdfpy) when the camera's
  pose in the robot frame is known, animated along the executed trial's joint trajectory.

Controls: a drop-down of frames/objects, sliders for k, the score threshold and the selected
hypothesis (by rank), per-layer toggles, and a panel with the selected hypothesis's scores,
source and pose error against the ground truth.

Without a known T_world_cam the camera sits at the origin, turned so that image "up" is +z.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.types import SOURCE_NAMES
from app.viewers._common import (
    backproject_colored,
    confidence_text,
    finite_range,
    grasp_segments_batch,
    pose_errors,
    score_colors,
    transform_points,
)
from app.viewers.run_folder import Run, RunFrame, load_run

# Camera frame -> display frame when the camera's world pose is unknown: x stays, image down
# (+y) becomes -z, viewing direction (+z) becomes +y.
_R_DISPLAY_CAM = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
MAX_CLOUD_POINTS = 60_000
MAX_HYP_POINTS = 200  # per hypothesis in point mode
GT_COLOR = (0, 230, 0)
SELECTED_COLOR = (255, 235, 0)
EXECUTED_COLOR = (255, 0, 255)


def port_is_free(host: str, port: int) -> bool:
    """True when nothing listens on (host, port); binds without SO_REUSEADDR."""
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
    except socket.gaierror as e:
        raise AppError(f"cannot resolve host {host!r} ({e}); pass --host 127.0.0.1 or a local address") from None
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) in viser's w-first order."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R).reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    return np.concatenate([q[:, 3:], q[:, :3]], axis=1).reshape(np.asarray(R).shape[:-2] + (4,))


def _hull(rf: RunFrame) -> tuple[np.ndarray, np.ndarray]:
    """A light mesh of the object: its own mesh when small enough, else the points' convex hull."""
    import trimesh

    mp = Path(rf.model.mesh_path) if rf.model.mesh_path else None
    if mp is not None and mp.is_file():
        try:
            m = trimesh.load(mp, force="mesh", process=False)
            if 0 < len(m.faces) <= 5000:
                return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)
        except Exception:  # noqa: BLE001 - any unreadable mesh falls back to the hull
            pass
    hull = trimesh.PointCloud(rf.model.points).convex_hull
    return np.asarray(hull.vertices, np.float32), np.asarray(hull.faces, np.uint32)


def _panda_urdf_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def _panda_cfg(q: np.ndarray | None, n_actuated: int) -> np.ndarray:
    """PyBullet-style Panda joints (7 arm [+ 2 fingers]) -> yourdfpy's actuated config."""
    home = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.04, 0.04])
    q = home if q is None else np.asarray(q, dtype=np.float64).reshape(-1)
    cfg = np.zeros(n_actuated)
    cfg[: min(7, len(q), n_actuated)] = q[: min(7, len(q), n_actuated)]
    if n_actuated > 7:
        cfg[7:] = q[7] if len(q) > 7 else 0.04
    return cfg


@dataclass
class ViewerPage:
    """A running page: `url`, `port`, `stop()`."""

    server: object
    host: str
    port: int
    run: Run
    notes: list[str] = field(default_factory=list)
    _state: object = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def stop(self) -> None:
        self.server.stop()


class _Page:
    """The scene and GUI of one server; rebuilds the scene when the frame drop-down changes."""

    def __init__(self, server, run: Run, load_robot: bool, notes: list[str]):
        self.server = server
        self.run = run
        self.notes = notes
        self.lock = threading.RLock()
        self.nodes: dict[str, object] = {}
        self.robot = None
        self.robot_n = 0
        self.rf: RunFrame | None = None
        self._build_gui()
        self.show(run.frames[0].name)
        # The arm last: its meshes are the biggest messages, so the estimate's layers reach the
        # browser first.
        if load_robot:
            self._load_robot()
            self._update_robot()
            self._apply_visibility()

    # ---- GUI -------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="medium")
        self.dd_frame = gui.add_dropdown("Frame / object", tuple(self.run.names()), initial_value=self.run.names()[0])
        self.md_info = gui.add_markdown("")
        with gui.add_folder("Hypotheses"):
            self.sl_k = gui.add_slider("Top k", min=1, max=2, step=1, initial_value=1)
            self.sl_thr = gui.add_slider("Score threshold", min=0.0, max=1.0, step=0.01, initial_value=0.0)
            self.dd_style = gui.add_dropdown("Draw as", ("mesh", "points"), initial_value="mesh")
            self.sl_sel = gui.add_slider("Selected (rank)", min=0, max=1, step=1, initial_value=0)
            self.md_sel = gui.add_markdown("")
        with gui.add_folder("Layers"):
            self.cb = {
                key: gui.add_checkbox(label, initial_value=True)
                for key, label in (
                    ("cloud", "Scene cloud"),
                    ("frustum", "Camera + image"),
                    ("hyps", "Hypotheses"),
                    ("selected", "Selected hypothesis"),
                    ("chosen", "Chosen pose (model colours)"),
                    ("gt", "Ground truth (green)"),
                    ("grasps", "Grasp candidates"),
                    ("executed", "Executed grasp (magenta)"),
                    ("robot", "Panda"),
                )
            }
        with gui.add_folder("Trial"):
            self.sl_step = gui.add_slider("Arm step", min=0, max=1, step=1, initial_value=0, disabled=True)
        self.md_notes = gui.add_markdown("")

        self.dd_frame.on_update(lambda _: self.show(self.dd_frame.value))
        self.sl_k.on_update(lambda _: self._update_hyps())
        self.sl_thr.on_update(lambda _: self._update_hyps())
        self.dd_style.on_update(lambda _: self._update_hyps())
        self.sl_sel.on_update(lambda _: self._update_selected())
        self.sl_step.on_update(lambda _: self._update_robot())
        for key, box in self.cb.items():
            box.on_update(lambda _, key=key: self._apply_visibility())

    def _load_robot(self) -> None:
        try:
            import yourdfpy
            from viser.extras import ViserUrdf
        except ImportError:
            self.notes.append("Panda hidden: yourdfpy is not installed (pip install yourdfpy).")
            return
        path = _panda_urdf_path()
        if not path.is_file():
            self.notes.append(f"Panda hidden: {path} is missing (pybullet_data incomplete).")
            return

        logging.getLogger("yourdfpy").setLevel(logging.ERROR)
        urdf = yourdfpy.URDF.load(
            path,
            build_scene_graph=True,
            load_meshes=True,
            filename_handler=lambda fname: str(path.parent / fname.replace("package://", "")),
        )
        self.robot = ViserUrdf(self.server, urdf, root_node_name="/robot", mesh_color_override=(0.55, 0.57, 0.62))
        self.robot_n = len(urdf.actuated_joint_names)

    # ---- scene -----------------------------------------------------------------------------
    def _add(self, key: str, handle) -> None:
        # viser replaces a node of the same name, so the old handle needs no remove().
        self.nodes[key] = handle

    def show(self, name: str) -> None:
        with self.lock:
            rf = self.run.get(name)
            self.rf = rf
            scene = self.server.scene
            est = rf.estimate
            K = rf.frame.K
            if rf.T_world_cam is not None:
                T_world_cam = rf.T_world_cam
            else:
                T_world_cam = np.eye(4)
                T_world_cam[:3, :3] = _R_DISPLAY_CAM
            self.T_world_cam = T_world_cam
            if rf.T_world_cam is not None:  # a robot world: z = 0 is the floor / table plane
                self._add(
                    "grid", scene.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, position=(0.0, 0.0, -0.001))
                )
            else:
                self._remove("grid")
            self._add(
                "cam",
                scene.add_frame(
                    "/cam",
                    wxyz=_wxyz(T_world_cam[:3, :3]),
                    position=T_world_cam[:3, 3],
                    show_axes=True,
                    axes_length=0.05,
                    axes_radius=0.002,
                ),
            )
            pts, cols = backproject_colored(rf.frame.rgb, rf.frame.depth, K, max_points=MAX_CLOUD_POINTS)
            self._add(
                "cloud",
                scene.add_point_cloud(
                    "/cam/cloud", pts.astype(np.float32), cols, point_size=0.003, point_shape="rounded"
                ),
            )
            cam = rf.frame.camera
            fov = 2 * np.arctan2(cam.height / 2, cam.fy)
            depth_med = float(np.median(rf.frame.depth[rf.frame.depth > 0])) if (rf.frame.depth > 0).any() else 1.0
            self._add(
                "frustum",
                scene.add_camera_frustum(
                    "/cam/frustum",
                    fov=fov,
                    aspect=cam.width / cam.height,
                    scale=0.12 * depth_med,
                    image=rf.frame.rgb,
                    thickness=0.002,
                ),
            )
            self.hull_v, self.hull_f = _hull(rf)
            rng = np.random.default_rng(0)
            mpts = rf.model.points
            self.sub = (
                mpts if len(mpts) <= MAX_HYP_POINTS else mpts[rng.choice(len(mpts), MAX_HYP_POINTS, replace=False)]
            )
            colors = (
                rf.model.colors
                if rf.model.has_color and rf.model.colors.max() > 0
                else np.full_like(rf.model.colors, 0.7)
            )
            T = est.T_cam_obj
            self._add(
                "chosen",
                scene.add_point_cloud(
                    "/cam/chosen",
                    mpts,
                    (colors * 255).astype(np.uint8),
                    point_size=0.004,
                    point_shape="circle",
                    wxyz=_wxyz(T[:3, :3]),
                    position=T[:3, 3],
                ),
            )
            if rf.gt_T_cam_obj is not None:
                G = rf.gt_T_cam_obj
                self._add(
                    "gt",
                    scene.add_point_cloud(
                        "/cam/gt", mpts, GT_COLOR, point_size=0.0025, wxyz=_wxyz(G[:3, :3]), position=G[:3, 3]
                    ),
                )
            else:
                self._remove("gt")
            self._add_grasps(rf)

            # Hypothesis controls for this frame.
            s = est.hypothesis_scores
            M = len(s)
            self.order = np.argsort(-s, kind="stable")
            self.lo, self.hi = finite_range(s)
            span = max(self.hi - self.lo, 1e-6)
            self.sl_k.max = max(M, 2)
            self.sl_k.value = max(1, min(M, 20))
            self.sl_thr.min = round(self.lo - 1e-3 * span, 6)
            self.sl_thr.max = round(self.hi + 1e-3 * span, 6)
            self.sl_thr.step = round(span / 100, 6) or 0.01
            self.sl_thr.value = self.sl_thr.min
            self.sl_sel.max = max(M - 1, 1)
            self.sl_sel.value = 0
            if rf.joint_trajectory is not None and len(rf.joint_trajectory) > 1:
                self.sl_step.disabled = False
                self.sl_step.max = len(rf.joint_trajectory) - 1
                self.sl_step.value = len(rf.joint_trajectory) - 1
            else:
                self.sl_step.disabled = True
            self._update_info()
            self._update_hyps()
            self._update_selected()
            self._update_robot()
            self._apply_visibility()
            self._set_initial_camera()

    def _remove(self, key: str) -> None:
        h = self.nodes.pop(key, None)
        if h is not None:
            h.remove()

    def _add_grasps(self, rf: RunFrame) -> None:
        scene = self.server.scene
        T_cam_obj = rf.estimate.T_cam_obj
        if rf.grasps:
            Tg = T_cam_obj[None] @ rf.grasp_T_obj
            seg = grasp_segments_batch(Tg, np.array([g.width for g in rf.grasps]))
            q = np.array([g.quality for g in rf.grasps])
            col = np.repeat(score_colors(q, 0.0, 1.0), 5, axis=0)
            self._add(
                "grasps",
                scene.add_line_segments(
                    "/cam/grasps", seg.astype(np.float32), np.repeat(col[:, None], 2, axis=1), thickness=0.002
                ),
            )
        else:
            self._remove("grasps")
        if rf.executed_grasp is not None:
            Tg = T_cam_obj @ rf.executed_grasp.T_obj_grasp
            seg = grasp_segments_batch(Tg[None], np.array([rf.executed_grasp.width]))
            self._add(
                "executed",
                scene.add_line_segments("/cam/executed", seg.astype(np.float32), EXECUTED_COLOR, thickness=0.005),
            )
        else:
            self._remove("executed")

    def _shown(self) -> np.ndarray:
        """Indices of the hypotheses to draw: the top k by score, above the threshold."""
        s = self.rf.estimate.hypothesis_scores
        top = self.order[: int(self.sl_k.value)]
        return top[s[top] >= float(self.sl_thr.value)]

    def _update_hyps(self) -> None:
        with self.lock:
            rf = self.rf
            idx = self._shown()
            T = rf.estimate.hypotheses.T_cam_obj[idx]
            cols = score_colors(rf.estimate.hypothesis_scores[idx], self.lo, self.hi)
            scene = self.server.scene
            if len(idx) == 0:
                self._remove("hyps")
            elif self.dd_style.value == "mesh":
                # Lower scores more transparent, so the good ones read first.
                t = (rf.estimate.hypothesis_scores[idx] - self.lo) / max(self.hi - self.lo, 1e-9)
                self._add(
                    "hyps",
                    scene.add_batched_meshes_simple(
                        "/cam/hyps",
                        self.hull_v,
                        self.hull_f,
                        batched_wxyzs=_wxyz(T[:, :3, :3]),
                        batched_positions=T[:, :3, 3],
                        batched_colors=cols,
                        batched_opacities=(0.25 + 0.5 * t).astype(np.float32),
                        opacity=1.0,
                        side="double",
                        flat_shading=True,
                        lod="off",
                    ),
                )
            else:
                P = transform_points(T, self.sub).reshape(-1, 3).astype(np.float32)
                C = np.repeat(cols, len(self.sub), axis=0)
                self._add("hyps", scene.add_point_cloud("/cam/hyps", P, C, point_size=0.0025))
            self._apply_visibility()
            self._update_info()

    def _update_selected(self) -> None:
        with self.lock:
            rf = self.rf
            est = rf.estimate
            M = len(est.hypothesis_scores)
            if M == 0:
                self._remove("selected")
                self.md_sel.content = "No hypotheses in this frame."
                return
            rank = int(min(self.sl_sel.value, M - 1))
            i = int(self.order[rank])
            T = est.hypotheses.T_cam_obj[i]
            self._add(
                "selected",
                self.server.scene.add_point_cloud(
                    "/cam/selected",
                    self.sub,
                    SELECTED_COLOR,
                    point_size=0.004,
                    wxyz=_wxyz(T[:3, :3]),
                    position=T[:3, 3],
                ),
            )
            lines = [
                f"**Hypothesis #{i}** (rank {rank + 1} of {M}{', chosen' if i == est.chosen_index else ''})",
                f"- scorer score: `{est.hypothesis_scores[i]:.4g}`",
                f"- generator score: `{est.hypotheses.scores[i]:.4g}`",
                f"- source: **{SOURCE_NAMES.get(int(est.hypotheses.source[i]), '?').upper()}**",
            ]
            if rf.gt_T_cam_obj is not None:
                e = pose_errors(T, rf.gt_T_cam_obj, rf.model.points)
                lines.append(
                    f"- error vs GT: {e['rot_deg']:.1f} deg, {e['trans_mm']:.1f} mm, "
                    f"ADD {e['add_mm']:.1f} mm, ADD-S {e['adds_mm']:.1f} mm"
                )
            else:
                lines.append("- error vs GT: no ground truth in this run")
            self.md_sel.content = "\n".join(lines)
            self._apply_visibility()

    def _update_robot(self) -> None:
        if self.robot is None or self.rf is None:
            return
        rf = self.rf
        jt = rf.joint_trajectory
        q = None if jt is None or len(jt) == 0 else jt[int(min(self.sl_step.value, len(jt) - 1))]
        with self.lock:
            self.robot.update_cfg(_panda_cfg(q, self.robot_n))

    def _update_info(self) -> None:
        rf = self.rf
        est = rf.estimate
        lines = [
            f"**{rf.meta.get('obj_name', rf.model.name)}** - scene {rf.frame.scene_id}, image {rf.frame.im_id}",
            f"{len(est.hypothesis_scores)} hypotheses, {len(self._shown())} shown; chosen #{est.chosen_index} "
            f"({confidence_text(est)})",
        ]
        if rf.gt_T_cam_obj is not None:
            e = pose_errors(est.T_cam_obj, rf.gt_T_cam_obj, rf.model.points)
            lines.append(
                f"Chosen + refined vs GT: {e['rot_deg']:.1f} deg, {e['trans_mm']:.1f} mm, ADD {e['add_mm']:.1f} mm"
            )
        if est.timings_s:
            lines.append("Timings: " + ", ".join(f"{k} {v:.3f} s" for k, v in est.timings_s.items()))
        if rf.executed_grasp is not None:
            ok = {True: "success", False: "failure", None: "outcome unknown"}[rf.executed_success]
            lines.append(f"Executed grasp: width {rf.executed_grasp.width * 100:.1f} cm, {ok}")
        lines.append("Colours: hypotheses red (high score) to blue (low); GT green; selected yellow.")
        self.md_info.content = "  \n".join(lines)
        self.md_notes.content = "  \n".join(self.notes)

    def _apply_visibility(self) -> None:
        for key, h in list(self.nodes.items()):
            if key in self.cb:
                h.visible = bool(self.cb[key].value)
        if self.robot is not None:
            self.robot.show_visual = (
                bool(self.cb["robot"].value) and self.rf is not None and self.rf.T_world_cam is not None
            )

    def _set_initial_camera(self) -> None:
        rf = self.rf
        T = self.T_world_cam
        target = T[:3, :3] @ rf.estimate.T_cam_obj[:3, 3] + T[:3, 3]
        # From beside the real camera (turned 40 deg about the vertical), so the frustum's image
        # does not hide the scene, and a little farther away than the camera.
        up = np.array([0.0, 0.0, 1.0])
        a = np.deg2rad(40.0)
        Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        eye = target + 1.1 * (Rz @ (T[:3, 3] - target)) + 0.08 * up
        ic = self.server.initial_camera
        ic.position = tuple(eye)
        ic.look_at = tuple(target)
        ic.up = (0.0, 0.0, 1.0)
        for client in self.server.get_clients().values():
            client.camera.position = tuple(eye)
            client.camera.look_at = tuple(target)


def serve(
    run_dir: str | Path,
    port: int = 8080,
    host: str = "127.0.0.1",
    block: bool = True,
    *,
    load_robot: bool = True,
    verbose: bool = True,
) -> ViewerPage:
    """Serve the page of `run_dir` on http://host:port/ (the next free port if that one is taken).

    With `block=True` runs until Ctrl-C; otherwise returns the running `ViewerPage` (call
    `.stop()`). Raises AppError for a run folder without results or an impossible port.
    """
    run = load_run(run_dir)
    if not (int(port) == 0 or 1024 <= int(port) <= 65535):  # below 1024 needs root; 0 picks a free one
        raise AppError(f"port {port} is out of range; choose one between 1024 and 65535 (0: any free port)")
    notes: list[str] = []
    requested = int(port)
    if requested != 0 and not port_is_free(host, requested):
        notes.append(f"port {requested} on {host} is in use; trying the next free port (pass --port to choose)")
        if verbose:
            print(f"viewer: {notes[-1]}", flush=True)
    import viser

    try:
        server = viser.ViserServer(host=host, port=requested, label="ZePHyR run viewer", verbose=False)
    except OSError as e:
        raise AppError(f"cannot serve on {host}:{port} ({e.strerror or e}); pass another --port or --host") from None
    actual = server.get_port()
    if requested not in (0, actual):
        notes.append(f"serving on port {actual} because {requested} is in use")
    server.scene.set_up_direction("+z")
    try:
        page = _Page(server, run, load_robot=load_robot, notes=notes)
    except BaseException:
        server.stop()
        raise
    vp = ViewerPage(server=server, host=host, port=actual, run=run, notes=notes, _state=page)
    if verbose:
        for n in notes[1:] if notes and notes[0].startswith("port ") else notes:
            print(f"viewer: {n}", flush=True)
        print(
            f"viewer: {len(run.frames)} frame(s) from {run.path} at {vp.url}"
            + ("" if host in ("127.0.0.1", "localhost") else " (reachable from the network)"),
            flush=True,
        )
    if block:
        if verbose:
            print("viewer: press Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            vp.stop()
    return vp
