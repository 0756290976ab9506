"""Candidate features and classifier scores inside the per-dataset graph, and model files.

The candidates task (``workflows/dataset.py``) calls :func:`dataset_context` once per dataset
(it reads the raw HU volume, derives gravity from the store's ``position`` and finds the
air–fluid levels) and :func:`feature_rows` once per estimator; the rows it returns are merged
into that estimator's candidates.csv rows (columns ``storage.results.FEATURE_COLUMNS`` and
``SCORE_COLUMNS``).
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path

import numpy as np

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import read_region

__all__ = ["dataset_context", "feature_rows", "read_model", "model_fingerprint", "DEFAULT_MODEL"]

# the shipped model, package data of ctc_cad (_ctc_cad/models/ in the source tree); "--model default" selects it
DEFAULT_MODEL = "default_classifier.json"


def dataset_context(store: str, attrs: dict) -> dict:
    """What the features need beyond the mesh: HU volume, gravity and air–fluid levels."""
    from ctc_cad.tasks.features import air_fluid_levels, gravity_direction

    hu = read_region(store)
    spacing = tuple(float(s) for s in attrs["spacing"])
    origin = tuple(float(o) for o in attrs["origin"])
    gravity = gravity_direction(
        attrs.get("position"),
        lps_affine=attrs.get("lps_affine"),
        synthetic=attrs.get("source_format") == "synthetic",
    )
    fluid = air_fluid_levels(hu, spacing=spacing, origin=origin, gravity=gravity)
    return {"hu": hu, "spacing": spacing, "origin": origin, "gravity": gravity, "fluid": fluid}


def feature_rows(surf: dict, cand: dict, values: dict, context: dict, *, model: dict | None = None) -> list:
    """Feature columns (and score, detected) for each candidate row of ``cand``."""
    from ctc_cad.tasks.classifier import score_table
    from ctc_cad.tasks.features import candidate_features

    feats = candidate_features(
        surf["verts"],
        surf["faces"],
        surf["normals"],
        cand["labels"],
        values,
        context["hu"],
        spacing=context["spacing"],
        origin=context["origin"],
        gravity=context["gravity"],
        fluid_points=context["fluid"],
    )
    n = len(cand["n_vertices"])
    if any(len(v) != n for v in feats.values()):
        raise ValueError("feature rows do not match the candidate rows")
    score = detected = None
    if model is not None and n:
        score, detected = score_table({**cand, **feats}, model)
    rows = []
    for k in range(n):
        row: dict[str, float | int | str] = {c: float(feats[c][k]) for c in rs.FEATURE_COLUMNS}
        row["score"] = float(score[k]) if score is not None and np.isfinite(score[k]) else ""
        row["detected"] = int(detected[k]) if detected is not None else ""
        rows.append(row)
    return rows


def read_model(spec: str | Path | None) -> dict | None:
    """A validated model: a JSON file, ``"default"`` (the shipped model) or None / ``"none"``."""
    from ctc_cad.tasks.classifier import load_model

    if spec is None or str(spec) == "none":
        return None
    if str(spec) == "default":
        text = (resources.files("ctc_cad") / "models" / DEFAULT_MODEL).read_text()
    else:
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"model {path} does not exist")
        text = path.read_text()
    model = load_model(text)
    return model


def model_fingerprint(model: dict | None) -> str | None:
    """Hash of a model's content (part of the run parameters: another model, other results)."""
    if model is None:
        return None

    def _plain(v):
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, list):
            return [_plain(x) for x in v]
        if isinstance(v, dict):
            return {k: _plain(x) for k, x in v.items()}
        return v

    text = json.dumps(_plain({k: v for k, v in model.items() if k != "training"}), sort_keys=True)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()
