"""Evaluation videos: frames of any ``make_env`` env, written as mp4."""

from __future__ import annotations

import numbers
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mspp_torchrl.reporting.files import _atomic_path
from mspp_torchrl.reporting.scalars import PathLike

__all__ = ["render_frame", "write_video"]


# -- video --------------------------------------------------------------------------------------
def write_video(
    frames: torch.Tensor | np.ndarray,
    path: PathLike,
    fps: float = 30,
    *,
    overwrite: bool = False,
) -> Path:
    """Writes uint8 RGB frames to an mp4 file (H.264 through imageio-ffmpeg).

    Frames are ``[T, 3, H, W]`` (TorchRL's ``pixels`` layout) or ``[T, H, W, 3]``; a shape
    that fits both (``[T, 3, H, 3]``) is read as ``[T, 3, H, W]``. Frames are encoded at their
    own size (``macro_block_size=1``, so 64 x 64 stays 64 x 64); an odd height or width is
    padded by repeating the last row or column, as the yuv420p pixel format needs even sizes.
    The file is written to a temporary name next to ``path`` and moved there when complete.

    Args:
        frames: a ``torch.Tensor`` or ``numpy.ndarray`` of dtype uint8, ``T >= 1`` frames.
        path: the mp4 file to write; its folder is created if needed.
        fps: frames per second, > 0.
        overwrite: replace ``path`` if it exists. If ``False`` (default) an existing file is
            never touched.

    Returns:
        ``path``.

    Raises:
        ValueError: ``frames`` is not a uint8 tensor/array of one of the shapes above, or
            ``fps`` is not a positive number.
        FileExistsError: ``path`` exists and ``overwrite`` is ``False``.

    Examples:
        >>> import tempfile, torch, imageio.v2 as imageio
        >>> from mspp_torchrl.reporting import write_video
        >>> frames = torch.zeros(4, 3, 64, 64, dtype=torch.uint8)
        >>> frames[:, 0] = torch.arange(4, dtype=torch.uint8).mul(60)[:, None, None]
        >>> path = write_video(frames, tempfile.mkdtemp() + "/episode.mp4", fps=10)
        >>> len(imageio.mimread(path)), imageio.mimread(path)[0].shape
        (4, (64, 64, 3))
    """
    if isinstance(frames, torch.Tensor):
        if frames.dtype != torch.uint8:
            raise ValueError(f"frames must have dtype uint8, got torch tensor of {frames.dtype}")
        array = frames.detach().cpu().numpy()
    elif isinstance(frames, np.ndarray):
        if frames.dtype != np.uint8:
            raise ValueError(f"frames must have dtype uint8, got numpy array of {frames.dtype}")
        array = frames
    else:
        raise ValueError(
            f"frames must be a torch.Tensor or numpy.ndarray, got {type(frames).__name__}"
        )
    shape = tuple(array.shape)
    if array.ndim != 4 or 3 not in (shape[1], shape[3]) or 0 in shape:
        raise ValueError(
            f"frames must have shape [T, 3, H, W] or [T, H, W, 3] with T, H, W >= 1, got {shape}"
        )
    if isinstance(fps, bool) or not isinstance(fps, numbers.Real) or not fps > 0:
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    if shape[1] == 3:
        array = array.transpose(0, 2, 3, 1)
    pad_h, pad_w = array.shape[1] % 2, array.shape[2] % 2
    if pad_h or pad_w:
        array = np.pad(array, ((0, 0), (0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    array = np.ascontiguousarray(array)
    path = Path(path)
    if not overwrite and path.exists():
        raise FileExistsError(
            f"path {str(path)!r} already exists; pass overwrite=True to replace it"
        )
    import imageio.v2 as imageio

    with _atomic_path(path, overwrite=overwrite) as tmp:
        writer = imageio.get_writer(
            tmp, format="FFMPEG", mode="I", fps=float(fps), codec="libx264",
            pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error",
        )
        try:
            for frame in array:
                writer.append_data(frame)
        finally:
            writer.close()
    return path


def render_frame(env: Any, *, size: int = 64) -> torch.Tensor:
    """Renders the current state of an env made by ``make_env``, for evaluation videos.

    Works for state and pixel envs (a pixel env's observed frames are not affected): DMC
    tasks render through physics camera 0, Gymnasium MuJoCo tasks through the env's default
    camera with their own MuJoCo renderer, i.e. the views pixel observations use. Renderers
    are created on first use and freed when the env is closed. The simulation is not stepped.

    Args:
        env: an env from [`make_env`][mspp_torchrl.envs.make_env] (a ``TransformedEnv``, also
            nested, or its base env).
        size: height and width in pixels (an integer >= 16).

    Returns:
        uint8 tensor ``[3, size, size]`` (channels first, like ``pixels``).

    Raises:
        TypeError: ``env`` was not made by ``make_env``.
        ValueError: invalid ``size``.

    Examples:
        >>> from mspp_torchrl.envs import make_env
        >>> from mspp_torchrl.reporting import render_frame
        >>> env = make_env("dmc:cartpole-balance", seed=0)
        >>> _ = env.reset()
        >>> frame = render_frame(env)
        >>> frame.dtype, tuple(frame.shape)
        (torch.uint8, (3, 64, 64))
        >>> env.close()
    """
    base = env
    for _ in range(32):  # unwrap TransformedEnv(TransformedEnv(...)) chains
        inner = getattr(base, "base_env", None)
        if inner is None or inner is base:
            break
        base = inner
    render = getattr(base, "render_rgb", None)
    if not callable(render):
        raise TypeError(
            f"env must be made by mspp_torchrl.envs.make_env, got {type(env).__name__}"
            f" (base env {type(base).__name__} has no render_rgb)"
        )
    frame = np.asarray(render(size))
    if frame.shape != (size, size, 3) or frame.dtype != np.uint8:
        raise RuntimeError(f"render_rgb returned {frame.dtype} {frame.shape}, expected uint8 "
                           f"({size}, {size}, 3)")
    return torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1)))
