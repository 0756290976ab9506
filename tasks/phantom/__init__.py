"""Seeded synthetic CT colonography (CTC) cohort: anatomy, lesions, acquisition, rendering.

A patient is a tortuous insufflated colon (a tube around a smooth 3-D centreline, lumen radius
varying along it) inside an elliptic body with subcutaneous fat, muscle, pericolic fat and
textured soft tissue, with haustral folds, polyps of the seed paper's size classes and shapes,
diverticula, bones, organs and (at paper scale) lung bases and a rectal tube. Each patient is
scanned supine and prone: the prone dataset is the same colon turned ~180 degrees about the
body's long axis, shifted, tilted and smoothly deformed by a few mm; in each dataset fluid pools
lie on the dependent side (+y, towards the table) with flat air-fluid levels, and stool balls
lie on the dependent wall, so stool moves between positions while polyps do not.

One module per job:

- :mod:`.plan`: the cohort plan (which polyps each patient has);
- :mod:`.anatomy` (with :mod:`.lesions` and :mod:`.organs`): a patient's anatomy;
- :mod:`.dataset` and :mod:`.acquisition`: one scan (pose, fluid, stool; grid, PSF, noise,
  table, field of view, metal streaks), :mod:`.frames` between their frames;
- :mod:`.render` (with :mod:`.render_colon`, :mod:`.render_extras`, :mod:`.voxels` and the
  distance fields of :mod:`.sdf`): the image, slab by slab;
- :mod:`.truth`: the ground truth;
- :mod:`.params`: every attenuation, size, count and probability, as named tables.

Frames: the *anatomy frame* is the supine dataset's physical frame (mm, (z, y, x), y towards the
patient's back, z towards the head). Each dataset's physical frame is ``origin + index *
spacing``; :func:`to_dataset_frame` / :func:`to_anatomy_frame` map between them.

Typical use (one dataset rendered alone)::

    plan = cohort_plan(29, seed=0)
    pat = patient_spec(plan[2], scale="paper")
    ds = dataset_spec(pat, "prone")
    hu, labels = render_block(ds, 0, 32)        # slices 0..31
    truth = ground_truth(ds)

References
----------
Huang A, Summers RM, Hara AK. Surface curvature estimation for automatic colonic polyp
detection. Proc. SPIE 5746, Medical Imaging 2005. The published facts behind the numbers here
(HU, noise, PSF, sizes, shape mix) are collected in ``docs/phantom.md``.
"""

from __future__ import annotations

from .anatomy import patient_spec
from .dataset import dataset_spec
from .frames import to_anatomy_frame, to_dataset_frame
from .params import LABELS, PAPER_COUNTS, SIZE_CLASSES
from .plan import cohort_plan
from .render import halo_slices, render, render_block, render_slabs
from .truth import ground_truth

__all__ = [
    "LABELS",
    "SIZE_CLASSES",
    "PAPER_COUNTS",
    "cohort_plan",
    "patient_spec",
    "dataset_spec",
    "render_block",
    "render_slabs",
    "render",
    "ground_truth",
    "to_dataset_frame",
    "to_anatomy_frame",
    "halo_slices",
]
