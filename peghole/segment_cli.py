"""``peghole segment train|eval|predict`` and ``peghole dataset segmentation`` (heavy modules
are imported inside the commands)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

import typer

from peghole.cli_common import fail
from peghole.perception.segment.predict import NETS

segment_app = typer.Typer(no_args_is_help=True, add_completion=False)
dataset_app = typer.Typer(no_args_is_help=True, add_completion=False)


# the choices from the one list of nets (perception.segment.predict.NETS)
Arch = Enum("Arch", {name: name for name in NETS}, type=str)
SegmenterKind = Enum("SegmenterKind", {name: name for name in (*NETS, "geometric")}, type=str)


@dataset_app.command("segmentation")
def dataset_segmentation(n: int = typer.Option(500, "--n", help="images (split 80/10/10: 400/50/50 for 500)"),
                         out: Path = typer.Option(..., help="output folder (meta.json, train/val/test.npz)"),
                         seed: int = typer.Option(0, help="scene i is drawn from default_rng([seed, i])")) -> None:
    """Render depth images of random plug scenes with per-pixel labels of workpiece B."""
    from rich.progress import Progress

    from peghole.errors import PegholeError
    from peghole.perception.segment.dataset import write_dataset

    try:
        with Progress(transient=True) as bar:
            task = bar.add_task("rendering", total=n)
            write_dataset(out, n, seed, progress=lambda i, total: bar.update(task, completed=i))
    except PegholeError as e:
        fail(e)
    typer.echo(f"wrote {n} images to {out}")


@segment_app.command("train")
def train_cmd(data: Path = typer.Option(..., help="data-set folder (peghole dataset segmentation)"),
              out: Path = typer.Option(..., help="checkpoint path (.pt)"),
              arch: Arch = typer.Option(Arch.attention_unet),
              epochs: int = typer.Option(50, help="the seed trains 50"), base_channels: int = typer.Option(8),
              threads: int = typer.Option(1, help="torch CPU threads"), seed: int = typer.Option(0),
              fp16_weights: bool = typer.Option(False, "--fp16-weights", help="store the weights as float16 "
                                                "(half the file; the net runs in float32)")) -> None:
    """Train a segmentation net (Adam 1e-3, batch 4, focal loss, ReduceLROnPlateau)."""
    from rich.progress import Progress

    from peghole.errors import PegholeError
    from peghole.perception.segment.predict import require_torch
    from peghole.perception.segment.train import TrainConfig, train

    try:
        require_torch()
        cfg = TrainConfig(arch=arch.value, epochs=epochs, base_channels=base_channels, threads=threads, seed=seed)
        with Progress() as bar:
            task = bar.add_task("training", total=epochs)

            def progress(e, n, rec):
                bar.update(task, completed=e, description=f"epoch {e}: loss {rec['train_loss']:.4f} "
                                                          f"val Dice {rec['val_dice']:.3f}")

            r = train(cfg, data, out, progress, fp16_weights=fp16_weights)
    except PegholeError as e:
        fail(e)
    typer.echo(json.dumps(r["metrics"], indent=2))


def _segmenter(kind: SegmenterKind, model: Path | None, data: Path | None):
    from peghole.perception.segment.predict import load_segmenter
    from peghole.sensors.camera import Intrinsics

    K = None
    if data is not None and kind is SegmenterKind.geometric:
        from peghole.perception.segment.dataset import load_meta

        K = Intrinsics(**load_meta(data)["intrinsics"])
    return load_segmenter(kind.value, model, K)


@segment_app.command("eval")
def eval_cmd(data: Path | None = typer.Option(None, help="data-set folder; none: render a fresh held-out split"),
             model: Path | None = typer.Option(None, help="checkpoint (default: shipped)"),
             segmenter: SegmenterKind = typer.Option(SegmenterKind.attention_unet),
             split: str = typer.Option("test"),
             n: int = typer.Option(50, "--n", min=1, help="without --data: scenes to render"),
             seed: int = typer.Option(1, "--seed", help="without --data: the scenes' seed (0 is the shipped models' "
                                      "training set, refused)"),
             noise: str = typer.Option("structured_light", help="without --data: structured_light, d435 or tof"),
             json_path: Path | None = typer.Option(None, "--json", help="write accuracy, dice, ms_per_image")) -> None:
    """Pixel accuracy and Dice of the part mask, and CPU ms per image, on a split (or, without
    ``--data``, on ``--n`` freshly rendered scenes of seed ``--seed``: held out from the training set)."""
    import time

    import numpy as np
    from rich.progress import track

    from peghole.errors import PegholeError
    from peghole.perception.segment.dataset import fresh_split, load_split
    from peghole.perception.segment.metrics import scores

    try:
        if data is None:
            from peghole.perception.segment.dataset import DOWNSAMPLE
            from peghole.perception.segment.predict import load_segmenter
            from peghole.perception.segment.scene import PlugSceneConfig
            from peghole.sensors.plug_sensor import PlugSensorConfig

            cfg = PlugSceneConfig(sensor=PlugSensorConfig(noise=noise))
            seg = load_segmenter(segmenter.value, model, cfg.camera.intrinsics(DOWNSAMPLE))
            s = fresh_split(n, seed, cfg)
            split = f"fresh (seed {seed}, {n} scenes, noise {noise})"
        else:
            seg = _segmenter(segmenter, model, data)
            s = load_split(data, split)
        preds, t = [], 0.0
        for d in track(s["depth"], description=f"segmenting {split}", transient=True):
            t0 = time.perf_counter()
            preds.append(seg.segment(d))
            t += time.perf_counter() - t0
        rep = scores(np.array(preds), s["label"] > 0)
        rep["ms_per_image"] = t / len(preds) * 1e3
        rep["segmenter"] = segmenter.value
        rep["split"] = split
    except (PegholeError, ValueError) as e:
        fail(e)
    typer.echo(json.dumps(rep, indent=2))
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(rep, indent=2))


@segment_app.command("predict")
def predict_cmd(depth: Path = typer.Argument(..., help=".npy z-depth image (H, W) in metres, 0 = no return, "
                                                        "net size (160x128) or full sensor size"),
                out: Path = typer.Option(..., help="mask output (.npy bool, and a .png beside it)"),
                model: Path | None = typer.Option(None), segmenter: SegmenterKind = typer.Option(SegmenterKind.attention_unet)) -> None:
    """Segment one depth image."""
    import numpy as np

    from peghole.errors import PegholeError
    from peghole.perception.segment.predict import segment_full

    try:
        d = np.load(depth)
        seg = _segmenter(segmenter, model, None)
        mask = seg.segment(d) if d.shape == (128, 160) else segment_full(seg, d, 8)
    except (PegholeError, OSError, ValueError) as e:
        fail(e)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.save(out, mask)
    import cv2

    cv2.imwrite(str(out.with_suffix(".png")), mask.astype(np.uint8) * 255)
    typer.echo(f"{int(mask.sum())} pixels of workpiece B; wrote {out} and {out.with_suffix('.png')}")
