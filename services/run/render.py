"""An elite's episode as a GIF: the joint positions of its playback, drawn by MuJoCo's renderer.

Rendering needs an OpenGL context: EGL or OSMesa headless, GLFW with a display (`MUJOCO_GL`).
"""

from __future__ import annotations

import os

from services.run.playback import Elite, evaluator, evaluator_config, trajectory, which

DEFAULT_WIDTH, DEFAULT_HEIGHT = 320, 240


def gl_backend() -> str:
    """MUJOCO_GL if set, else glfw with a DISPLAY, else egl (headless)."""
    return os.environ.get("MUJOCO_GL", "").lower().strip() or ("glfw" if os.environ.get("DISPLAY") else "egl")


def _renderer(model, width: int, height: int):
    """`mujoco.Renderer` on the GL backend `gl_backend()` names.

    MuJoCo picks its GL backend from MUJOCO_GL once, when it is first imported (long before this: the
    tasks import it), and falls back to GLFW, which needs a display. So the Renderer is given the wanted
    backend's GLContext here instead. MUJOCO_GL itself is not set for the process: a backend whose library
    is missing (OSMesa) makes `import mujoco` itself fail.
    """
    import mujoco
    from mujoco.rendering.classic import gl_context

    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            GLContext = getattr(gl_context, "GLContext", None)
        loaded = getattr(gl_context, "GLContext", None)
        gl_context.GLContext = GLContext
        try:
            return mujoco.Renderer(model, height=height, width=width)
        finally:
            gl_context.GLContext = loaded
    except Exception as err:
        raise RuntimeError(
            f"rendering needs an OpenGL context (EGL or OSMesa headless, GLFW with a display), and none could be "
            f"created with MUJOCO_GL={backend} ({type(err).__name__}: {err}). Set MUJOCO_GL=egl or osmesa where "
            "one is installed; playing back without a video (the return/descriptor printout) still works.") from err


def render(elite: Elite, path: str, seed: int | None = None, episode_length: int | None = None,
           width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT, fps: float | None = None,
           stochastic: bool | None = None, key=None, camera: str | int | None = "track") -> str:
    """Play the elite's episode (the same key and slot as `playback.play`) and write its frames to a GIF.

    One frame for the start and one per step alive, at `fps` (default: real time, 1 / the task's control
    dt). `camera`: a model camera's name or id (the tasks' models have a tracking camera, "track"), or None
    for MuJoCo's default free camera. Raises RuntimeError when no OpenGL context can be created.
    """
    if not str(path).lower().endswith(".gif"):
        raise ValueError(f"the video is written as a GIF: give a path ending in .gif, got {path!r}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width and height must be positive, got {width} x {height}")
    import mujoco
    from PIL import Image

    task = evaluator(evaluator_config(elite, which(elite, seed, key), episode_length, stochastic)).task
    model = task.mj_model
    offscreen = (int(model.vis.global_.offwidth), int(model.vis.global_.offheight))
    if width > offscreen[0] or height > offscreen[1]:
        raise ValueError(f"{width} x {height} exceeds the model's offscreen buffer {offscreen[0]} x {offscreen[1]}")
    if isinstance(camera, str):
        camera = camera if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) >= 0 else None
    qpos, _ = trajectory(elite, seed, episode_length, stochastic, key)
    renderer = _renderer(model, int(width), int(height))
    try:
        data = mujoco.MjData(model)
        frames = []
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            if camera is None:
                renderer.update_scene(data)
            else:
                renderer.update_scene(data, camera=camera)
            frames.append(Image.fromarray(renderer.render()))
    finally:
        renderer.close()
    duration_ms = max(10, int(round(1000.0 / (fps or 1.0 / task.dt))))
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration_ms, loop=0)
    return str(path)
