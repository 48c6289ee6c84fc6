"""Issue 24 on a small simulated cross-season pair: the recognizers' defaults find a revisit
driven the other way in another season, cylindrical Gabor matches the opposite direction, the
shipped learned models load and retrieve, and `map build` chooses MSCD's effective layers on its
own session (the shared orchard build with MSCD, conftest.py) and keeps them in map.db.

The pair (as in benchmarks/bench_recognition.py, smaller): an orchard block of two 16 m rows
with the sensor pitched 10 deg down, mapped twice the same way in summer; the queries drive
the block once backwards 0.5 m aside, in spring and in summer. Measured when written (default
config, 105 database places, 49 queries): levelled Scan Context and calibrated MSCD 0.98
Recall@1 in spring, single-layer MSCD 0.65, Scan Context without levelling 0.10; cylindrical
Gabor in summer 0.51 with opposite-direction sequences a place's length on, 0.00 without; the
shipped TriLoc-NetVLAD / IS-CAT / dictionary models 0.14 / 0.10 / 0.16 in spring.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import ahead, run_maps, simulate_command

from pipelines.eval_recognition import (
    EvaluationSettings, describe_session, make_spec_recognizer, parse_recognizer_spec, score_recognizers,
)
from slam.config import LoopmapConfig, load_config

LAYOUT = dict(seed=3, rows=2, row_length=16.0, max_speed=2.0, mount_pitch=10.0)
RECOGNIZERS = {
    "default": LoopmapConfig().recognizer.name,  # what `map build` uses
    "mscd": "mscd",
    "mscd-single": "mscd-single",
    "unlevelled": "scan-context:level=false",
    "cylindrical-gabor": "cylindrical-gabor",
}
# Recall@1 of the shipped models on this pair's reversed spring queries when they were trained
# (docs/learned.md *Shipped models*; chance is about 0.01).
RECALL_WHEN_SHIPPED = {"triloc-netvlad": 0.14, "iscat": 0.10, "sci-dictionary": 0.16}
LEARNED = tuple(RECALL_WHEN_SHIPPED)
# The learned ones with no model given: the models loopmap ships (descriptors/learned/models).
RECOGNIZERS.update({name: name for name in LEARNED})


@ahead()
def pair(folder: Path) -> dict[str, Path]:
    """The database session and the two query sessions, simulated side by side."""
    sessions = {"db": dict(cruises=2)}
    for season in ("spring", "summer"):
        sessions[season] = dict(cruises=1, season=season, reverse=True, route_offset=(0.5, 0.0))
    for result in run_maps(*[simulate_command(folder / name, "orchard", **LAYOUT, **options)
                             for name, options in sessions.items()]):
        assert result.returncode == 0, result.stderr
    return {name: folder / name for name in sessions}


@pytest.fixture(scope="module")
def described(pair: dict[str, Path]):
    """The recognizers (the layered ones calibrated on the database session) and the three
    sessions described with them."""
    config = load_config(None)
    specs = [parse_recognizer_spec(f"{spec},label={label}" if ":" in spec else f"{spec}:label={label}")
             for label, spec in RECOGNIZERS.items()]
    recognizers = {spec.label: make_spec_recognizer(spec) for spec in specs}
    sessions = {name: describe_session(folder / "bag", folder / "ground_truth.tum", config, recognizers)
                for name, folder in pair.items()}
    return recognizers, sessions, config


def _recall_at_1(described, query: str, opposite_offset: int | None = None) -> dict[str, float]:
    from descriptors.layer_selection import calibration_gap

    recognizers, sessions, config = described
    offset = calibration_gap(config.keyframes) if opposite_offset is None else opposite_offset
    results = score_recognizers(recognizers, {label: {} for label in recognizers}, sessions["db"], sessions[query],
                                False, EvaluationSettings(opposite_offset=offset))[0]
    assert all(entry["queries_with_true_match"] >= 40 for entry in results.values())
    return {label: entry["recall@1"] for label, entry in results.items()}


def test_defaults_find_a_reversed_revisit_across_the_season(described) -> None:
    recall = _recall_at_1(described, "spring")
    # The defaults at 0.98 when measured; single-layer MSCD 0.65 and Scan Context on tilted
    # places 0.10: a default that falls back to either fails here.
    assert recall["default"] >= 0.85 and recall["mscd"] >= 0.85
    assert recall["mscd-single"] < recall["mscd"] - 0.1
    assert recall["unlevelled"] < 0.5


def test_mscd_default_chose_its_layers_on_the_database_session(described) -> None:
    recognizers, _, _ = described
    mscd = recognizers["mscd"]
    assert not mscd.needs_calibration and mscd.variant == "effective"
    # The canopy tops and the sky above 4 m (layers 6-7 of -2..6 m) never tell places apart.
    assert mscd.layers and max(mscd.layers) < 6


def test_cylindrical_gabor_matches_the_opposite_direction(described) -> None:
    with_offset = _recall_at_1(described, "summer")["cylindrical-gabor"]
    without = _recall_at_1(described, "summer", opposite_offset=0)["cylindrical-gabor"]
    # Measured 0.51 and 0.00: the reversed visit's place holds what the database place a
    # place's length further on holds, and PCA turns it the database's way round.
    assert with_offset >= 0.35
    assert without <= 0.15 < with_offset


@pytest.mark.slow
def test_map_build_chooses_mscd_layers_and_stores_them(mscd_orchard_build: Path) -> None:
    """On the shared orchard build with MSCD (conftest.py): a session that revisits itself,
    as the database session here does."""
    from descriptors import from_state
    from slam.database import open_database

    out = mscd_orchard_build
    summary = json.loads((out / "summary.json").read_text())
    (calibration,) = summary["layer_calibration"]
    assert calibration["recognizer"] == "mscd" and calibration["chosen"] and calibration["triplets"] > 0
    database = open_database(out / "map.db")
    entry = database.recognizers["mscd"]
    assert entry.state["layers"] == calibration["layers"] and entry.state["variant"] == "effective"
    restored = entry.recognizer(from_state)
    assert not restored.needs_calibration
    # The stored descriptors are the chosen layers of each place (and loops were found with them).
    assert np.shape(entry.descriptors)[1] == len(calibration["layers"])
    assert summary["accepted_loops"] >= 1


def test_the_shipped_learned_models_load_and_retrieve(described) -> None:
    from descriptors.learned.base import shipped_model
    from descriptors.learned.model_file import load_model

    recognizers, _, _ = described
    recall = _recall_at_1(described, "spring")
    for name in LEARNED:
        shipped = load_model(shipped_model(name))
        # The recognizer made with no model is the shipped one, trained on simulated sessions
        # only (benchmarks/train_shipped_models.py), none of them this pair's.
        assert recognizers[name].training == shipped.training
        assert all(session["bag"].startswith(("pair1", "indoor1")) for session in shipped.training["sessions"])
        # Chance is one place in 105: half of what was measured is still 5-8 times chance.
        assert recall[name] >= 0.5 * RECALL_WHEN_SHIPPED[name], (name, recall[name])
