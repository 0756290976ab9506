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
from scipy.spatial import cKDTree

from ctc_cad.storage import results as rs
from ctc_cad.storage.volume import RegionReader
from ctc_cad.tasks.evaluation import jsonable

__all__ = [
    "dataset_context",
    "feature_rows",
    "centreline_of",
    "match_inputs",
    "match_columns",
    "pair_datasets",
    "score_rows",
    "read_model",
    "model_fingerprint",
    "DEFAULT_MODEL",
    "MATCH_MIN_VERTICES",
]

# the shipped model, package data of ctc_cad (_ctc_cad/models/ in the source tree); "--model default" selects it
DEFAULT_MODEL = "default_classifier.json"


def dataset_context(store, attrs: dict) -> dict:
    """What the features need beyond the mesh: HU volume, gravity and air–fluid levels
    (``store``: a path or an open :class:`RegionReader`)."""
    from ctc_cad.tasks.features import air_fluid_levels, gravity_direction

    hu = RegionReader.of(store).read()
    spacing = tuple(float(s) for s in attrs["spacing"])
    origin = tuple(float(o) for o in attrs["origin"])
    gravity = gravity_direction(
        attrs.get("position"),
        lps_affine=attrs.get("lps_affine"),
        synthetic=attrs.get("source_format") == "synthetic",
    )
    fluid = air_fluid_levels(hu, spacing=spacing, origin=origin, gravity=gravity)
    return {"hu": hu, "spacing": spacing, "origin": origin, "gravity": gravity, "fluid": fluid}


def feature_rows(
    surf: dict, cand: dict, values: dict, context: dict, *, model: dict | None = None, areas=None
) -> list:
    """Feature columns (and score, detected) for each candidate row of ``cand`` (``areas``: the
    mesh's vertex areas, if the caller has them).

    The supine–prone columns (``tasks.matching.MATCH_FEATURES``) are left empty: they need the
    other position's candidates (:func:`match_columns`). ``model`` scores here only if it does
    not use them (:func:`score_rows` scores once they are filled).
    """
    from ctc_cad.tasks.classifier import score_table
    from ctc_cad.tasks.features import candidate_features
    from ctc_cad.tasks.matching import MATCH_FEATURES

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
        areas=areas,
    )
    n = len(cand["n_vertices"])
    if any(len(v) != n for v in feats.values()):
        raise ValueError("feature rows do not match the candidate rows")
    score = detected = None
    if (
        model is not None
        and n
        and not set(MATCH_FEATURES) & set(model["features"])
        and not model.get("method")
        and not model.get("methods")
    ):
        score, detected = score_table({**cand, **feats}, model)
    rows = []
    for k in range(n):
        row: dict[str, float | int | str] = {
            c: float(feats[c][k]) if c in feats else "" for c in rs.FEATURE_COLUMNS
        }
        row["score"] = float(score[k]) if score is not None and np.isfinite(score[k]) else ""
        row["detected"] = int(detected[k]) if detected is not None else ""
        row["mark"] = ""  # the candidate ids come later: score_rows names the marks
        rows.append(row)
    return rows


# candidates of the other position that count as partners: the paper's smallest cluster (N = 9);
# smaller clusters are everywhere and would match anything
MATCH_MIN_VERTICES = 9


def centreline_of(surf: dict) -> dict | None:
    """The lumen centreline of a dataset's wall mesh (``tasks.matching.lumen_centreline``) as
    JSON-able lists, or None when the mesh holds no lumen large enough."""
    from ctc_cad.tasks.matching import lumen_centreline

    try:
        cl = lumen_centreline(surf["verts"], surf["normals"])
    except ValueError:
        return None
    return {"points": np.round(cl["points"], 3).tolist(), "s_mm": np.round(cl["s_mm"], 3).tolist()}


def match_inputs(rows: list, centreline: dict | None) -> dict:
    """What the other position needs of a dataset: its centreline and, per method and
    candidate rule, the positions (N, 3) mm of its candidates of at least
    :data:`MATCH_MIN_VERTICES` vertices (keyed ``method`` for the paper's filter,
    ``method/rule`` for another rule)."""
    zyx: dict[str, list] = {}
    for r in rows:
        if int(float(r["n_vertices"])) >= MATCH_MIN_VERTICES:
            zyx.setdefault(_match_key(r), []).append([float(r[c]) for c in "zyx"])
    return {"centreline": centreline, "zyx": zyx}


def _match_key(row) -> str:
    """A row's partners are the other position's rows of its own estimator and rule."""
    rule = str(row.get("rule") or "paper")
    return str(row["method"]) if rule == "paper" else f"{row['method']}/{rule}"


def match_columns(rows: list, own: dict, partner: dict | None) -> list:
    """``matched`` and ``match_distance_mm`` for each candidates.csv row of a dataset.

    ``own`` and ``partner`` come from :func:`match_inputs` (the partner: the patient's other
    position). Every row (of any size) is carried into the other position and measured against
    the partner's candidates of its own method and rule; the distance is capped at
    ``tasks.matching.MATCH_CAP_MM`` (also when the partner has no such candidate). Both columns
    are empty without a partner or a centreline.
    """
    from ctc_cad.tasks.matching import MATCH_CAP_MM, MATCH_TOLERANCE_MM, map_points, register_centrelines

    empty = [{"matched": "", "match_distance_mm": ""} for _ in rows]
    if partner is None or own.get("centreline") is None or partner.get("centreline") is None:
        return empty
    a = {k: np.asarray(v, dtype=np.float64) for k, v in own["centreline"].items()}
    b = {k: np.asarray(v, dtype=np.float64) for k, v in partner["centreline"].items()}
    if min(len(a["s_mm"]), len(b["s_mm"])) < 3:  # a lumen too short to have a course
        return empty
    reg = register_centrelines(a["points"], a["s_mm"], b["points"], b["s_mm"])
    zyx = np.array([[float(r[c]) for c in "zyx"] for r in rows]).reshape(-1, 3)
    moved = map_points(zyx, a["points"], reg)
    out = []
    trees: dict = {}
    for k, r in enumerate(rows):
        m = _match_key(r)
        if m not in trees:
            pts = np.asarray(partner["zyx"].get(m, []), dtype=np.float64).reshape(-1, 3)
            trees[m] = cKDTree(pts) if len(pts) else None
        d = MATCH_CAP_MM if trees[m] is None else min(float(trees[m].query(moved[k])[0]), MATCH_CAP_MM)
        out.append({"matched": int(d <= MATCH_TOLERANCE_MM), "match_distance_mm": d})
    return out


def pair_datasets(info: dict) -> dict:
    """The other position of each dataset: ``info`` maps dataset ids to (patient_id, position);
    a dataset is paired when its patient has exactly one supine and one prone dataset."""
    by_patient: dict = {}
    for d, (patient, position) in info.items():
        by_patient.setdefault(str(patient), {}).setdefault(str(position).lower(), []).append(d)
    pairs = {}
    for pos in by_patient.values():
        sup, pro = pos.get("supine", []), pos.get("prone", [])
        if len(sup) == 1 and len(pro) == 1:
            pairs[sup[0]], pairs[pro[0]] = pro[0], sup[0]
    return pairs


def score_rows(rows: list, model: dict | None) -> None:
    """Fill ``score``, ``detected`` and ``mark`` of candidates.csv rows (in place) with a model.

    A model trained on one estimator's candidates (its ``method``) scores only that
    estimator's rows; a model of several (``methods``) scores theirs and merges them into marks
    (``tasks.classifier.score_marks``). Other rows keep the three columns empty. ``mark`` is
    the ``candidate_id`` of the mark a scored row belongs to; ``detected`` is 1 on the first
    row of each mark at the operating point, so each detected spot is one row.
    """
    from ctc_cad.tasks.classifier import score_marks, scores_row

    if model is None or not rows:
        return
    cols = {*model["features"], "n_vertices", "method", "rule", "z", "y", "x"}
    table = {f: [r.get(f, "") for r in rows] for f in cols if f in ("method", "rule") or f in rows[0]}
    score, detected, mark = score_marks(table, model)
    for k, r in enumerate(rows):
        if mark[k] < 0 and not scores_row(r.get("method", ""), r.get("rule", ""), model):
            continue  # another estimator's or rule's row: not this model's
        r["score"] = float(score[k]) if np.isfinite(score[k]) else ""
        r["detected"] = int(detected[k])
        r["mark"] = str(rows[mark[k]].get("candidate_id", mark[k])) if mark[k] >= 0 else ""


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

    text = json.dumps(jsonable({k: v for k, v in model.items() if k != "training"}), sort_keys=True)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()
