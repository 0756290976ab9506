"""Ground truth of a dataset: every lesion, fold, stool ball, pool and organ in its own frame."""

from __future__ import annotations

import math

import numpy as np

from .dataset import submerged
from .frames import to_dataset_frame
from .params import CENTRELINE_STEP_MM, LABELS

__all__ = ["ground_truth"]


def _r3(v):
    return [round(float(x), 3) for x in np.asarray(v, dtype=np.float64).ravel()]


def ground_truth(spec):
    """Ground truth of a dataset, JSON-able, positions in the dataset's own frame (mm).

    Parameters
    ----------
    spec : dict
        From :func:`dataset_spec`.

    Returns
    -------
    truth : dict
        ``patient_id``, ``dataset_id``, ``position``;
        ``polyps``: list of ``polyp_id`` (same in both positions), ``centre_mm`` [z, y, x],
        ``apex_mm``, ``base_mm``, ``normal`` (unit, base to apex: a pedunculated head swings
        towards gravity), ``wall_normal`` (unit, the wall's, into the lumen), ``diameter_mm``,
        ``height_mm``, ``size_class``, ``shape``, ``on_fold``, ``submerged`` (apex under
        fluid), ``patient_id``, ``position``;
        ``folds``: ``fold_id``, ``centre_mm`` (crest middle), ``height_mm``, ``thickness_mm``,
        ``arc_deg``; ``stool``: ``stool_id``, ``centre_mm``, ``diameter_mm``, ``tagged``;
        ``fluid``: ``level_y_mm`` (flat level, fluid at larger y), ``s_range_mm``, ``tagged``,
        ``hu``; ``diverticula``, ``other_air``, ``rectal_tube``;
        ``acquisition``: ``shape``, ``spacing``, ``origin``, ``psf_mm``, ``noise_hu``
        {air, tissue}, ``tagged``, ``scale``; ``transform``: the rigid part (R, pivots) and
        the deformation amplitude; ``variant`` ("stress") only for the stress variant of
        :func:`dataset_spec`.
    """
    if not isinstance(spec, dict) or "transform" not in spec:
        raise ValueError("spec must come from dataset_spec()")
    pat = spec["patient"]
    truth = {
        "patient_id": spec["patient_id"],
        "dataset_id": spec["dataset_id"],
        "position": spec["position"],
        "polyps": _polyps(spec),
        "folds": _folds(spec),
        **_objects(spec),
        "rectal_tube": None,
        "anatomy": _extras(spec),
        "acquisition": _acquisition(spec),
        "transform": _transform(spec),
        "generator": "ctc_cad.tasks.phantom",
    }
    if pat["rectal_tube"] is not None:
        truth["rectal_tube"] = {
            "tip_mm": _r3(to_dataset_frame(spec, pat["rectal_tube"]["tip"])[0]),
            "bulb_diameter_mm": 2 * pat["rectal_tube"]["bulb_mm"],
        }
    if spec.get("variant", "default") != "default":
        truth["variant"] = spec["variant"]
    return truth


def _objects(spec):
    """Stool, fluid pools, diverticula, fatty bumps and other air, in the dataset's frame."""
    pat = spec["patient"]
    return {
        "stool": [
            {
                "stool_id": st["stool_id"],
                "centre_mm": _r3(to_dataset_frame(spec, st["centre"])[0]),
                "diameter_mm": round(st["diameter_mm"], 2),
                "tagged": st["tagged"],
            }
            for st in spec["stool"]
        ],
        "fluid": [
            {
                "level_y_mm": round(pl["level_y_mm"], 3),
                "s_range_mm": _r3(pl["s_range_mm"]),
                "tagged": spec["tagged"],
                "hu": round(spec["fluid_hu"], 1),
            }
            for pl in spec["pools"]
        ],
        "diverticula": [
            {
                "centre_mm": _r3(to_dataset_frame(spec, d["centre"])[0]),
                "diameter_mm": round(2 * d["radius_mm"], 2),
            }
            for d in pat["diverticula"]
        ],
        "distractors": [
            {
                "kind": bp["kind"],
                "centre_mm": _r3(to_dataset_frame(spec, bp["centre"])[0]),
                "diameter_mm": round(bp["diameter_mm"], 2),
                "label": bp["label"],
            }
            for bp in pat.get("bumps", [])
        ],
        "other_air": [
            {
                "kind": o["kind"],
                "centre_mm": _r3(to_dataset_frame(spec, o["centre"])[0]),
                "radii_mm": _r3(o["radii_mm"]),
            }
            for o in pat["other_air"]
        ],
    }


def _polyps(spec):
    R = np.asarray(spec["transform"]["R"])
    out = []
    for p in spec["patient"]["polyps"]:
        pose = spec["polyp_pose"][p["polyp_id"]]
        pts = to_dataset_frame(spec, [pose["centre"], pose["apex"], p["base"]])
        out.append(
            {
                "polyp_id": p["polyp_id"],
                "patient_id": spec["patient_id"],
                "position": spec["position"],
                "centre_mm": _r3(pts[0]),
                "apex_mm": _r3(pts[1]),
                "base_mm": _r3(pts[2]),
                "normal": _r3(R @ np.asarray(pose["axis"])),
                "wall_normal": _r3(R @ np.asarray(p["normal"])),
                "diameter_mm": round(float(p["diameter_mm"]), 2),
                "height_mm": round(p["height_mm"], 2),
                "size_class": p["size_class"],
                "shape": p["shape"],
                "on_fold": bool(p["on_fold"]),
                "submerged": bool(submerged(spec, p)),
            }
        )
    return out


def _folds(spec):
    cl = spec["patient"]["centreline"]
    out = []
    for f in spec["patient"]["folds"]:
        i = int(round(f["s_mm"] / CENTRELINE_STEP_MM))
        phi = f["phi0"] + f["arc"] / 2
        u = math.cos(phi) * cl["n1"][i] + math.sin(phi) * cl["n2"][i]
        crest = cl["c"][i] + u * (cl["r"][i] - f["height_mm"])
        out.append(
            {
                "fold_id": f["fold_id"],
                "centre_mm": _r3(to_dataset_frame(spec, crest)[0]),
                "height_mm": round(f["height_mm"], 2),
                "thickness_mm": round(f["thickness_mm"], 2),
                "arc_deg": round(float(np.rad2deg(f["arc"])), 1),
                "tilt_deg": round(float(np.rad2deg(np.arctan(f.get("tilt", [0.0])[0]))), 1),
            }
        )
    return out


def _acquisition(spec):
    acq = spec["acquisition"]
    return {
        "shape": list(spec["shape"]),
        "spacing": _r3(spec["spacing"]),
        "origin": _r3(spec["origin"]),
        "psf_mm": acq["psf_mm"],
        "noise_hu": dict(acq["noise_hu"]),
        "tagged": spec["tagged"],
        "scale": spec["scale"],
        "colon_length_mm": round(spec["patient"]["length_mm"], 1),
    }


def _transform(spec):
    t = spec["transform"]
    deform_amp = float(sum(sum(a for a, _, _ in comp) for comp in t["deform"]) / 3.0) if t["deform"] else 0.0
    return {
        "R": [_r3(row) for row in np.asarray(t["R"])],
        "pivot": _r3(t["pivot"]),
        "pivot_ds": _r3(t["pivot_ds"]),
        "deform_amplitude_mm": round(deform_amp, 2),
    }


def _extras(spec):
    """Bones, metal, bladder, stomach, table and field of view in the dataset's frame."""
    ex = spec["patient"]["extras"]
    dx = spec["extras"]

    def at(c):
        return _r3(to_dataset_frame(spec, c)[0])

    out = {
        "solids": [
            {"kind": s["kind"], "centre_mm": at(s["centre"]), "label": s["label"]} for s in ex["solids"]
        ],
        "prosthesis": None,
        "bladder": None,
        "stomach": None,
        "table": {k: round(float(v), 3) for k, v in dx["table"].items()},
        "fov": None,
        "streaks": dx["streaks"] is not None,
    }
    if ex["prosthesis"] is not None:
        out["prosthesis"] = {
            "side": "left" if ex["prosthesis"]["side"] > 0 else "right",
            "head_mm": at(ex["prosthesis"]["parts"][0]["c"]),
            "hu": ex["prosthesis"]["hu"],
            "label": LABELS["metal"],
        }
    if ex["bladder"] is not None:
        bl = ex["bladder"]
        out["bladder"] = {
            "centre_mm": at(bl["centre"]),
            "radii_mm": _r3(bl["radii_mm"]),
            "contrast": bl["contrast"],
            "hu": round(bl["hu"], 1),
            "label": LABELS["bladder"],
        }
    if ex["stomach"] is not None:
        out["stomach"] = {
            "centre_mm": at(ex["stomach"]["centre"]),
            "radii_mm": _r3(ex["stomach"]["radii_mm"]),
            "level_y_mm": round(spec["stomach_level_y_mm"], 3),
            "label": LABELS["stomach_gas"],
        }
    if dx["fov"] is not None:
        out["fov"] = {
            "centre_yx_mm": _r3(dx["fov"]["centre_yx"]),
            "radius_mm": round(dx["fov"]["radius_mm"], 3),
            "pad_hu": dx["fov"]["pad_hu"],
            "truncates_body": bool(dx["fov"]["radius_mm"] < spec["patient"]["body"]["ax"] * 1.05),
        }
    return out
