"""The segmentation data set: rendered depth images of random plug scenes with per-pixel labels
from the ray caster, split 400 / 50 / 50 like the seed.

Format of a data-set folder (``write_dataset``):

* ``meta.json``: ``format`` ("peghole-segmentation-1"), ``seed``, ``downsample``, the image
  ``intrinsics`` (width, height, fx, fy, cx, cy; pixels), ``T_base_cam`` (4 x 4, the true
  camera), the ``scene`` config (``PlugSceneConfig`` as JSON) and ``splits`` (name -> count).
* ``train.npz``, ``val.npz``, ``test.npz``: ``depth`` (N, H, W) float32 z-depth in metres,
  0 = no return; ``label`` (N, H, W) uint8, 1 = workpiece B; ``T_cam_part`` (N, 4, 4) float64,
  B's true pose in the camera frame; ``index`` (N,) int64, the scene index.

Scene i is ``sample_scene(cfg, default_rng([seed, i]))`` and its image noise draws from the
same generator, so any image can be rendered again, e.g. at the sensor's full resolution for the
pose benchmark. Images are 160 x 128 (``downsample`` 8 of the 1280 x 1024 sensor).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import numpy as np

from peghole import spatial
from peghole.errors import ConfigError
from peghole.perception.segment.scene import PlugSceneConfig, render_scene, sample_scene

FORMAT = "peghole-segmentation-1"
SPLITS = (("train", 400), ("val", 50), ("test", 50))
DOWNSAMPLE = 8


def split_sizes(n: int) -> list[tuple[str, int]]:
    """400 / 50 / 50 for n = 500, the same 80 / 10 / 10 shares otherwise."""
    if n < 3:
        raise ConfigError(f"a data set needs at least 3 images (one per split), got --n {n}")
    n_val = max(1, round(0.1 * n))
    return [("train", n - 2 * n_val), ("val", n_val), ("test", n_val)]


def render_sample(cfg: PlugSceneConfig, seed: int, i: int, downsample: int = DOWNSAMPLE):
    """(depth, label, T_cam_part, scene) of scene i."""
    rng = np.random.default_rng([seed, i])
    scene = sample_scene(cfg, rng)
    depth, label = render_scene(cfg, scene, rng, downsample)
    return depth, label, spatial.invert(cfg.T_base_cam()) @ scene.T_base_part, scene


def write_dataset(out: str | Path, n: int = 500, seed: int = 0, cfg: PlugSceneConfig | None = None,
                  downsample: int = DOWNSAMPLE, progress: Callable[[int, int], None] | None = None) -> Path:
    cfg = cfg or PlugSceneConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    K = cfg.camera.intrinsics(downsample)
    i = 0
    sizes = split_sizes(n)
    for name, count in sizes:
        d, lab, T, idx = [], [], [], []
        for _ in range(count):
            depth, label, T_cam_part, _ = render_sample(cfg, seed, i, downsample)
            d.append(depth), lab.append(label), T.append(T_cam_part), idx.append(i)
            i += 1
            if progress:
                progress(i, n)
        np.savez_compressed(out / f"{name}.npz", depth=np.array(d, np.float32), label=np.array(lab, np.uint8),
                            T_cam_part=np.array(T), index=np.array(idx, np.int64))
    meta = {"format": FORMAT, "seed": seed, "downsample": downsample,
            "intrinsics": {"width": K.width, "height": K.height, "fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
            "T_base_cam": cfg.T_base_cam().tolist(), "scene": json.loads(cfg.model_dump_json()),
            "splits": dict(sizes)}
    (out / "meta.json").write_text(json.dumps(meta, indent=2))
    return out


def fresh_split(n: int, seed: int, cfg: PlugSceneConfig | None = None, downsample: int = DOWNSAMPLE) -> dict[str, np.ndarray]:
    """``n`` scenes rendered now (``render_sample(cfg, seed, i)``, i < n) as a split (depth,
    label, T_cam_part, index); seed 0 is refused: it is the shipped models' training set."""
    if seed == 0:
        raise ConfigError("seed 0 renders the shipped models' training scenes; give another --seed for a held-out split")
    cfg = cfg or PlugSceneConfig()
    rows = [render_sample(cfg, seed, i, downsample)[:3] for i in range(n)]
    return {"depth": np.array([r[0] for r in rows], np.float32), "label": np.array([r[1] for r in rows], np.uint8),
            "T_cam_part": np.array([r[2] for r in rows]), "index": np.arange(n)}


def load_meta(folder: str | Path) -> dict:
    p = Path(folder) / "meta.json"
    if not p.is_file():
        raise ConfigError(f"{folder} is not a segmentation data set (no meta.json); make one with "
                          "`peghole dataset segmentation --n 500 --out DIR`")
    meta = json.loads(p.read_text())
    if meta.get("format") != FORMAT:
        raise ConfigError(f"{p}: format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def load_split(folder: str | Path, split: str) -> dict[str, np.ndarray]:
    load_meta(folder)
    p = Path(folder) / f"{split}.npz"
    if not p.is_file():
        raise ConfigError(f"{p} is missing; splits are train, val, test")
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


def net_input(depth: np.ndarray) -> np.ndarray:
    """The net's two input channels (2, H, W) float32 from a z-depth image (H, W), metres:
    the height above each row's median depth (the table dominates every row, so the camera's
    tilt cancels) in units of 2 cm, clipped to [-2, 4], and the return mask (1 = a return)."""
    z = np.asarray(depth, np.float64)
    valid = z > 0
    zr = np.where(valid, z, np.nan)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(zr, axis=1, keepdims=True)
    med = np.where(np.isfinite(med), med, np.nanmedian(zr) if valid.any() else 0.0)
    h = np.where(valid, np.clip((med - z) / 0.02, -2.0, 4.0), 0.0)
    return np.stack([h, valid.astype(np.float64)]).astype(np.float32)
