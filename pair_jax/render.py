"""Videos of a trained policy on sampled (or named) tasks, drawn by MuJoCo's renderer.

``pair-jax render RUN_DIR_OR_FILE [-o video.mp4] [--episodes 4] [--task hard] [--variant V]``

A several-seed run shows its first seed; a sweep run (``run.sweep``) its first variant's,
or with ``--variant V`` variant V's first seed.

The episodes run as one jitted program on the run's env (the policy's mode unless
``--stochastic``); the ``mjx.Data`` of every step comes back to the host, goes into
a host ``MjData`` (``mjx.get_data``, then ``mj_forward`` so that every derived
quantity matches ``qpos``) and is drawn by ``mujoco.Renderer`` from the env's
``top`` camera when it has one (else its first camera, else a free camera). The goal is drawn in every frame: the env's
``goal`` site is moved to it when the model has one in the world body, else a
sphere of the success radius is added to the renderer's scene. The last frame of
each episode (and ``--hold`` copies of it) gets a green border if the episode
succeeded, red if not.

Output: mp4 when an encoder is available (``imageio`` with ``imageio-ffmpeg``:
``pip install -e '.[render]'``), else GIF (imageio's or Pillow's writer).

OpenGL: ``MUJOCO_GL`` picks MuJoCo's backend; unset, this module picks ``egl`` on a
machine with an NVIDIA device and ``osmesa`` otherwise (software rendering:
``apt-get install libosmesa6``). ``select_gl`` must run before ``mujoco`` is first
imported to take effect through the environment; if ``mujoco`` is already
imported, the renderer's context class is swapped for the chosen backend's.
"""

from __future__ import annotations

import glob
import os
import sys
from dataclasses import dataclass
from typing import Any

GL_BACKENDS = ("egl", "osmesa", "glfw")


class RenderError(RuntimeError):
    """Rendering is impossible here (no OpenGL backend, no model, bad arguments)."""


# ------------------------------------------------------------------------ OpenGL
def default_gl() -> str:
    """``egl`` where an NVIDIA device is present, else ``osmesa``."""
    return "egl" if glob.glob("/dev/nvidia[0-9]*") else "osmesa"


def select_gl(backend: str | None = None) -> str:
    """Chooses MuJoCo's OpenGL backend: ``backend``, else ``$MUJOCO_GL``, else ``default_gl()``.

    Before ``mujoco`` is imported this sets ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``
    where unset); afterwards it points the renderer's context class at the backend.
    Returns the backend's name.
    """
    backend = (backend or os.environ.get("MUJOCO_GL") or default_gl()).lower()
    if backend not in GL_BACKENDS:
        raise RenderError(f"unknown OpenGL backend {backend!r}; choose one of {GL_BACKENDS}")
    if "mujoco" not in sys.modules:
        os.environ["MUJOCO_GL"] = backend
        if backend in ("egl", "osmesa"):
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
        return backend
    from mujoco.rendering.classic import gl_context

    current = getattr(gl_context, "GLContext", None)
    if current is None or not current.__module__.startswith(f"mujoco.{backend}"):
        if backend in ("egl", "osmesa"):
            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
        try:
            module = __import__(f"mujoco.{backend}", fromlist=["GLContext"])
        except Exception as e:  # ImportError, or PyOpenGL set up for another platform
            raise RenderError(_gl_help(backend, e)) from e
        gl_context.GLContext = module.GLContext
    return backend


def _gl_help(backend: str, err: BaseException) -> str:
    return (
        f"MuJoCo's renderer could not start OpenGL backend {backend!r}: "
        f"{type(err).__name__}: {err}\n"
        "  osmesa (CPU, software): apt-get install libosmesa6, then MUJOCO_GL=osmesa\n"
        "  egl (GPU): an NVIDIA driver with libEGL, then MUJOCO_GL=egl\n"
        "  glfw: a display (X server)"
    )


def make_renderer(model, height: int, width: int, backend: str | None = None):
    """A ``mujoco.Renderer`` of ``model`` (whose offscreen buffer it enlarges if needed)."""
    backend = select_gl(backend)
    import mujoco

    model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
    model.vis.global_.offheight = max(model.vis.global_.offheight, height)
    try:
        return mujoco.Renderer(model, height, width, max_geom=model.ngeom + model.nsite + 256)
    except Exception as e:  # noqa: BLE001 (OpenGL errors come in many types)
        raise RenderError(_gl_help(backend, e)) from e


# ------------------------------------------------------------------ the episodes
@dataclass
class Episodes:
    """Host copies of rendered episodes.

    Attributes:
      data: per episode, the list of host ``MjData`` of steps ``0 .. length``.
      goals: ``[E, goal_size]`` desired goals.
      lengths: ``[E]`` env steps of each episode (to success, time limit or max_steps).
      success: ``[E]`` whether each episode reached its goal.
    """

    data: list[list[Any]]
    goals: Any
    lengths: Any
    success: Any


#: the physics fields a frame keeps (``data`` leaves ``[T+1, E, ...]``); the host draws
#: from ``mj_forward`` of them, so that a Warp state (whose contacts are one pool for all
#: envs, not one slice per env) renders as a JAX one does
FRAME_FIELDS = ("qpos", "qvel", "ctrl", "mocap_pos", "mocap_quat")


def make_rollout(env, nets, num_episodes: int, max_steps: int, task: str | None = None,
                 deterministic: bool = True):
    """Jitted ``rollout(params, rng) -> (data [T+1, E], goals, lengths, success)``.

    ``T = max_steps``; episodes are stepped to ``T`` (past their end, which the
    caller cuts off at ``lengths``); ``data`` holds ``FRAME_FIELDS``.
    """
    import jax
    import jax.numpy as jnp

    from pair_jax.blocks.evaluate import play, start_states

    def frame(state):  # what a host MjData needs to draw (either physics backend)
        d = state.pipeline_state
        return {k: getattr(d, k) for k in FRAME_FIELDS if hasattr(d, k)}

    def rollout(params, rng):
        k_reset, k_run = jax.random.split(rng)
        state = start_states(env, k_reset, num_episodes, task)
        solved, length, traj = play(env, nets, params, state, k_run, max_steps, deterministic,
                                    record=frame)
        traj = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), frame(state),
                                      traj)
        return traj, state.info["goal"], length, solved

    return jax.jit(rollout)


def run_episodes(env, nets, params, rng, num_episodes: int = 4, max_steps: int | None = None,
                 task: str | None = None, deterministic: bool = True) -> Episodes:
    """Runs the episodes and brings each step's physics to host ``MjData``."""
    import jax
    import mujoco
    import numpy as np

    model = _host_model(env)
    steps = int(max_steps or env.episode_length)
    traj, goals, lengths, success = jax.device_get(
        make_rollout(env, nets, num_episodes, steps, task, deterministic)(params, rng))
    episodes = []
    for e in range(num_episodes):
        n = int(lengths[e]) + 1
        frames = []
        for t in range(n):
            d = mujoco.MjData(model)
            for k, x in traj.items():
                getattr(d, k)[...] = np.asarray(x[t, e]).reshape(getattr(d, k).shape)
            mujoco.mj_forward(model, d)  # the kinematics of the frame's state
            frames.append(d)
        episodes.append(frames)
    return Episodes(episodes, np.asarray(goals), np.asarray(lengths), np.asarray(success))


def _host_model(env):
    model = getattr(env, "mj_model", None)
    if model is None:
        raise RenderError(f"env {getattr(env, 'name', env)!r} has no mj_model to render")
    return model


# ---------------------------------------------------------------------- drawing
def goal_position(env, goal, model) -> Any:
    """World xyz of a goal: its first 3 entries if it has 3 or more, else xy at the
    height of the model's ``goal`` site (0 if none)."""
    import numpy as np

    goal = np.asarray(goal, np.float64)
    if goal.shape[-1] >= 3:
        return goal[:3]
    z = 0.0
    sid = _goal_site(model)
    if sid is not None:
        z = float(model.site_pos[sid][2])
    return np.array([goal[0], goal[1] if goal.shape[-1] > 1 else 0.0, z])


def _goal_site(model) -> int | None:
    import mujoco

    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
    return sid if sid >= 0 and model.site_bodyid[sid] == 0 else None


def add_marker(scene, pos, radius: float, rgba=(0.1, 0.85, 0.1, 0.5)) -> None:
    """Appends a sphere at ``pos`` to a renderer's scene (after ``update_scene``)."""
    import mujoco
    import numpy as np

    if scene.ngeom >= scene.maxgeom:
        raise RenderError("the renderer's scene is full; cannot draw the goal marker")
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                        np.array([radius, 0.0, 0.0]), np.asarray(pos, np.float64),
                        np.eye(3).flatten(), np.asarray(rgba, np.float32))
    scene.ngeom += 1


def _border(frame, rgb, width: int = 2):
    frame = frame.copy()
    frame[:width], frame[-width:], frame[:, :width], frame[:, -width:] = rgb, rgb, rgb, rgb
    return frame


def draw(env, episodes: Episodes, width: int = 320, height: int = 240,
         camera: str | int | None = None, marker: str = "auto", hold: int = 0,
         backend: str | None = None) -> list:
    """Frames (``uint8 [H, W, 3]``) of every episode in turn.

    ``marker``: ``site`` moves the model's ``goal`` site to the goal, ``scene`` adds a
    sphere of the success radius, ``auto`` the site when the model has one.
    Each episode gives ``length + 1 + hold`` frames.
    """
    import copy

    import numpy as np

    model = copy.deepcopy(_host_model(env))  # the goal site is moved in this copy only
    sid = _goal_site(model)
    if marker == "auto":
        marker = "site" if sid is not None else "scene"
    if marker == "site" and sid is None:
        raise RenderError("the model has no 'goal' site in its world body; use marker='scene'")
    if marker not in ("site", "scene"):
        raise RenderError(f"marker must be auto, site or scene, got {marker!r}")
    if marker == "scene" and sid is not None:
        model.site_rgba[sid, 3] = 0.0  # the site stays where the XML put it: hide it
    renderer = make_renderer(model, height, width, backend)
    if camera is None:
        import mujoco

        top = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top")
        camera = top if top >= 0 else (0 if model.ncam else -1)  # else the model's first
    radius = float(np.clip(getattr(env, "success_threshold", 0.05) or 0.05, 1e-3, 10.0))
    frames = []
    try:
        for datas, goal, ok in zip(episodes.data, episodes.goals, episodes.success):
            pos = goal_position(env, goal, model)
            if marker == "site":
                model.site_pos[sid] = pos
            for i, d in enumerate(datas):
                if marker == "site":  # a world-body site: its world position is site_pos
                    d.site_xpos[sid] = pos
                renderer.update_scene(d, camera=camera)
                if marker == "scene":
                    add_marker(renderer.scene, pos, radius)
                frame = renderer.render()
                if i == len(datas) - 1:
                    frame = _border(frame, (40, 200, 40) if ok else (220, 40, 40))
                    frames.extend([frame] * (1 + hold))
                else:
                    frames.append(frame)
    finally:
        renderer.close()
    return frames


# ---------------------------------------------------------------------- writing
def mp4_available() -> bool:
    """Whether imageio can write mp4 here (imageio with the imageio-ffmpeg binary)."""
    try:
        import imageio.v2  # noqa: F401
        import imageio_ffmpeg

        return os.path.exists(imageio_ffmpeg.get_ffmpeg_exe())
    except Exception:  # noqa: BLE001 (ImportError, RuntimeError when no binary)
        return False


def write_video(frames: list, path: str, fps: float) -> str:
    """Writes ``frames`` to ``path``; an ``.mp4`` becomes ``.gif`` without an encoder.

    Returns the path written. A GIF's consecutive identical frames are merged by
    the writer into one frame of their summed duration.
    """
    if not frames:
        raise RenderError("no frames to write")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    root, ext = os.path.splitext(path)
    ext = ext.lower()
    if ext not in (".mp4", ".gif"):
        raise RenderError(f"{path}: the video must be .mp4 or .gif")
    if ext == ".mp4" and not mp4_available():
        path, ext = root + ".gif", ".gif"
        print(f"note: no mp4 encoder (pip install -e '.[render]' for imageio-ffmpeg); "
              f"writing {path}", file=sys.stderr)
    if ext == ".mp4":
        import warnings

        import imageio.v2 as imageio

        with warnings.catch_warnings():
            # the encoder is a subprocess (fork + exec at once, which is safe under JAX)
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called",
                                    category=RuntimeWarning)
            with imageio.get_writer(path, fps=fps, codec="libx264", quality=8,
                                    macro_block_size=16, ffmpeg_log_level="error") as w:
                for f in frames:
                    w.append_data(f)
        return path
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:],
                   duration=max(int(round(1000 / fps)), 20), loop=0)
    return path


# ------------------------------------------------------------------- a run's policy
def resolve(path: str) -> tuple[str, int | None]:
    """``(run_dir, step)`` of a run directory, its ``checkpoints/`` or one checkpoint.

    ``step`` is None for "the latest".
    """
    path = os.path.abspath(path)
    base, parent = os.path.basename(path), os.path.basename(os.path.dirname(path))
    if os.path.exists(os.path.join(path, "config.json")):
        return path, None
    if base == "checkpoints":
        return os.path.dirname(path), None
    if base.isdigit() and parent == "checkpoints":
        return os.path.dirname(os.path.dirname(path)), int(base)
    raise RenderError(f"{path} is neither a run directory (with config.json) nor one of its "
                      "checkpoints (runs/<name>/checkpoints/<step>)")


def load_policy(path: str, variant: int | None = None):
    """``(trainer, params, meta)`` of a run's checkpoint (see ``resolve``) or a portable
    file, by ``pair_jax.run.ckpt.load.load_policy``; a several-lane run (``run.num_seeds``
    seeds, a sweep's variants) shows its first lane, or with ``variant`` that variant's
    first seed (``pick_lane``). ``meta["lane"]`` is the lane shown, ``meta["lane_name"]``
    it in words (``""`` for a one-lane run)."""
    from pair_jax.run.ckpt import CheckpointError, load
    from pair_jax.run.loop import lane_name

    if os.path.isfile(path):  # one file from `pair-jax export` / run.export_every
        run_dir, step = path, None
    else:
        run_dir, step = resolve(path)
    try:
        trainer, params, meta = load.load_policy(run_dir, step)
    except CheckpointError as e:  # PortableError too
        raise RenderError(str(e)) from None
    k = pick_lane(trainer.cfg, variant)
    name = lane_name(trainer, k) if trainer.stacked else ""
    return trainer, trainer.seed_state(params, k), {**meta, "lane": k, "lane_name": name}


def pick_lane(cfg, variant: int | None) -> int:
    """The lane ``render`` shows: the first (``variant`` None), else the first seed of
    ``variant``; ``ConfigError`` naming ``--variant`` and its range when the run has no
    such variant (``pair_jax.sweep.variant_lanes``)."""
    from pair_jax import sweep

    return sweep.variant_lanes(cfg, variant)[0]


def render(path: str, out: str | None = None, episodes: int = 4, task: str | None = None,
           seed: int = 0, max_steps: int | None = None, width: int = 320, height: int = 240,
           camera: str | None = None, fps: float | None = None, hold: int = 10,
           deterministic: bool = True, marker: str = "auto", backend: str | None = None,
           log=None, variant: int | None = None) -> dict:
    """Renders a run's policy on ``episodes`` tasks to a video; returns what it did.

    ``variant``: of a sweep run, the variant whose first seed is shown (``load_policy``).
    ``out`` defaults to ``<run_dir>/render-<env_steps>.mp4`` (``-variant<V>`` before the
    suffix with ``variant``). The result has ``path``, ``frames`` (written), ``lengths``,
    ``success``, ``fps`` and ``lane`` (the lane of the run's state shown).
    """
    import jax

    log = log or sys.stdout
    select_gl(backend)  # before mujoco's renderer is first used
    trainer, params, meta = load_policy(path, variant)
    env = trainer.env
    if task is not None and task not in env.tasks:
        raise RenderError(f"env {env.name!r} has no task {task!r}; known: {sorted(env.tasks)}")
    eps = run_episodes(env, trainer.nets, params, jax.random.PRNGKey(seed), episodes,
                       max_steps, task, deterministic)
    frames = draw(env, eps, width, height, camera, marker, hold, backend)
    fps = fps or (1.0 / env.dt if getattr(env, "dt", None) else 20.0)
    if out is None:
        of_variant = "" if variant is None else f"-variant{variant}"
        out = os.path.join(meta["run_dir"], f"render-{int(meta['env_steps'])}{of_variant}.mp4")
    written = write_video(frames, out, fps)
    for i, (n, ok) in enumerate(zip(eps.lengths, eps.success)):
        print(f"episode {i}: {'success' if ok else 'failure'} after {int(n)} steps", file=log)
    of_lane = f" {meta['lane_name']}" if meta["lane_name"] else ""
    print(f"wrote {written} ({len(frames)} frames at {fps:g} fps; {env.name}{of_lane} "
          f"{task or 'sampled tasks'}; checkpoint {meta['step']} at {int(meta['env_steps']):,} "
          f"env steps)", file=log)
    return {"path": written, "frames": len(frames), "lengths": eps.lengths.tolist(),
            "success": eps.success.tolist(), "fps": fps, "lane": meta["lane"]}


def build_parser(prog: str = "pair-jax render"):
    import argparse

    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", metavar="CHECKPOINT_OR_RUN_DIR",
                   help="runs/<name> (its latest checkpoint) or runs/<name>/checkpoints/<step>")
    p.add_argument("-o", "--out", default=None,
                   help="video to write, .mp4 or .gif (default <run_dir>/render-<env_steps>.mp4)")
    p.add_argument("--episodes", type=int, default=4, help="episodes (tasks) in the video")
    p.add_argument("--task", default=None, help="a named task of the env (e.g. 'hard')")
    p.add_argument("--seed", type=int, default=0, help="seed of the tasks (and of --stochastic)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="cut episodes after this many steps (default: the env's time limit)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--camera", default=None, help="camera name (default: 'top', else the model's first camera)")
    p.add_argument("--fps", type=float, default=None, help="default: real time (1 / env.dt)")
    p.add_argument("--hold", type=int, default=10,
                   help="extra copies of each episode's last frame")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mode")
    p.add_argument("--marker", default="auto", choices=("auto", "site", "scene"),
                   help="how the goal is drawn: the model's goal site, or a sphere in the scene")
    p.add_argument("--variant", type=int, default=None, metavar="V",
                   help="a sweep run's variant V (0, 1, ...: the 'variant' column of its "
                        "metrics.csv): its first seed is shown (default: the run's first lane)")
    p.add_argument("--gl", default=None, choices=GL_BACKENDS,
                   help="MuJoCo OpenGL backend (default: $MUJOCO_GL, else egl with an NVIDIA "
                        "device, else osmesa)")
    return p


def main(argv: list[str] | None = None, prog: str = "pair-jax render") -> int:
    args = build_parser(prog).parse_args(argv)
    for name in ("episodes", "width", "height", "max_steps"):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f"error: --{name.replace('_', '-')} must be >= 1", file=sys.stderr)
            return 2
    try:
        select_gl(args.gl)  # sets MUJOCO_GL before anything imports mujoco
    except RenderError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    from pair_jax.errors import ConfigError
    from pair_jax.run.ckpt import CheckpointError

    try:
        render(args.path, args.out, args.episodes, args.task, args.seed, args.max_steps,
               args.width, args.height, args.camera, args.fps, max(args.hold, 0),
               not args.stochastic, args.marker, args.gl, variant=args.variant)
    except ConfigError as e:  # bad input (a --variant the run lacks): nothing written
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (RenderError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0
