"""`map calibrate-layers`: choose the effective height layers of a multi-layer polar
recognizer (MSCD, multi-layer Scan Context) on a mapped session (TriLoc-NetVLAD, Sec. III.B).

The session's places are sampled as `map build` does, at the given poses
(``pipelines.places``); each becomes the recognizer's full layer stack (``layer_stack``), and
``descriptors.layer_selection.select_effective_layers`` draws (query, positive <= 1.5 m,
negative >= 3 m) triplets and ranks the layers by their SSIM differences. The result is a YAML
file whose ``layers`` list the recognizers read through their ``layers_file`` option, with the
per-layer statistics and what it was calibrated on beneath it.

Calibrate on training data only: evaluating on the session the layers were chosen on flatters
the ``effective`` variant.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from slam.config import LoopmapConfig
from slam.errors import InputError


def calibrate_layers(
    bag: Path, poses: Path, out: Path, config: LoopmapConfig, recognizer: str = "mscd",
    layers: int | None = None, triplets: int = 3000, seed: int = 0, topic: str | None = None,
    force: bool = False, progress: bool = True, **selection_options: Any,
):
    """Run the selection and write ``out``; returns (``LayerSelection``, recognizer label)."""
    from descriptors.layer_selection import calibration_gap, select_effective_layers, write_layers_file
    from pipelines.eval_recognition import make_spec_recognizer, parse_recognizer_spec
    from pipelines.places import PlaceSampler, read_reference_poses
    from pipelines.progress import progress_bar

    out = Path(out)
    if out.exists() and (out.is_dir() or not force):
        raise InputError(f"{out} exists: pass --force to replace it" if out.is_file() else f"{out} is a folder")
    if not out.parent.is_dir():
        raise InputError(f"folder of {out} does not exist")
    if triplets < 1:
        raise InputError("--triplets must be at least 1")
    spec = parse_recognizer_spec(recognizer)
    if layers is not None:
        if layers < 2:
            raise InputError("--layers must be at least 2")
        spec.options["n_layers"] = layers
    # The full stack is what selection works on, whatever variant the name defaults to.
    spec.options.setdefault("variant", "multi")
    model = make_spec_recognizer(spec)
    if not hasattr(model, "layer_stack"):
        raise InputError(f"recognizer {spec.name} has no height layers to choose from")

    reference = read_reference_poses(poses)
    sampler = PlaceSampler(bag, reference, config, topic=topic)
    stacks, positions = [], []
    with progress_bar(f"places: {Path(bag).name}", len(sampler), progress) as bar:
        for sample in sampler.samples(bar.advance):
            stacks.append(model.layer_stack(sample.place.points))
            positions.append(sample.position.copy())
    # Positives must be revisits, not the next keyframe (which shares most of the place's scans).
    min_index_gap = calibration_gap(config.keyframes)
    selection = select_effective_layers(
        stacks, np.asarray(positions), triplets=triplets, min_index_gap=min_index_gap, seed=seed,
        **selection_options,
    )
    state = {k: (list(v) if isinstance(v, tuple) else v) for k, v in model.state().items() if k not in ("layers", "variant")}
    write_layers_file(out, selection, extra={
        "recognizer": spec.name,
        "recognizer_options": state,
        "calibrated_on": {
            "bag": str(bag), "poses": str(poses), "pose_frame": reference.frame, "places": len(stacks),
            "min_index_gap": min_index_gap, "seed": seed, "config_digest": config.digest(),
        },
    })
    return selection, spec.name


def selection_table(selection, recognizer: str):
    """A rich table of the per-layer statistics, the chosen layers marked."""
    from rich.table import Table

    table = Table(title=f"{recognizer} layers ({selection.triplets} triplets; 0 = lowest)")
    for column in ("layer", "dif < 0", f"dif >= {selection.threshold:g}", "mean dif", "score", "chosen"):
        table.add_column(column, justify="right")
    for layer in range(len(selection.score)):
        table.add_row(
            str(layer), f"{selection.negative_share[layer]:.3f}", f"{selection.strong_share[layer]:.3f}",
            f"{selection.mean_difference[layer]:+.3f}", f"{selection.score[layer]:+.3f}",
            "yes" if layer in selection.layers else "",
        )
    return table
