"""The phantom's parameters: attenuation (HU), sizes (mm), counts and probabilities, as named tables.

Every number the generator draws from lives here, with its unit and, where it has one, its
published source (short names as in docs/phantom.md, "Sources"). A range ``(lo, hi)`` is drawn
uniformly per patient or per dataset unless its comment says otherwise; a ``{"paper": ...,
"test": ...}`` table holds the value of each scale (the test scale is a short colon segment in a
body about 0.4 times the size, so that it renders in a fraction of a second).

All values are Python floats and ints on purpose: a NumPy scalar here would promote float32
image arithmetic to float64 and change the rendered volumes.
"""

from __future__ import annotations

__all__ = ["LABELS", "SIZE_CLASSES", "PAPER_COUNTS"]

# ---- labels and classes (public) -------------------------------------------------------------

#: voxel-centre structure labels (docs/internal-api.md, docs/phantom.md "Labels")
LABELS = {
    "outside": 0,
    "body": 1,
    "fat": 2,
    "wall": 3,
    "fold": 4,
    "polyp": 5,
    "stool": 6,
    "fluid": 7,
    "tagged_fluid": 8,
    "lumen": 9,
    "other_air": 10,
    "bone": 11,
    "metal": 12,
    "bladder": 13,
    "table": 14,
    "fov_padding": 15,
    "stomach_gas": 16,
    "small_bowel_gas": 17,
    "calcification": 18,
}
#: polyp diameter ranges (mm) drawn per class; the evaluation's class edges are 6, 10, 20 mm
SIZE_CLASSES = {"small": (3.0, 5.5), "medium": (6.0, 9.5), "large": (10.0, 19.5), "mass": (20.0, 32.0)}
#: polyps per class in the seed paper's cohort of PAPER_PATIENTS patients
PAPER_COUNTS = {"small": 5, "medium": 12, "large": 15, "mass": 21}
PAPER_PATIENTS = 29
SCALES = ("test", "paper")
POSITIONS = ("supine", "prone")

# ---- cohort plan -----------------------------------------------------------------------------

#: clinical shape mix (Zhu 2011: sessile 50 %, pedunculated 44 %, flat 6 %); of the masses
#: only this fraction is pedunculated (85 % sessile), flat lesions only among the non-masses
SHAPE_MIX = {"flat": 0.06, "pedunculated": 0.44, "pedunculated_of_masses": 0.15}
FLAT_MAX_DIAMETER_MM = 15.0  # flat lesions are rarely large
MAX_POLYPS_PER_PATIENT = 5
#: shape of the gamma-distributed patient weights: an overdispersed allocation (some patients
#: none, a few several)
PATIENT_WEIGHT_GAMMA = 1.2

# ---- geometry constants ----------------------------------------------------------------------

CENTRELINE_STEP_MM = 0.5  # arclength between centreline samples
AIR_HU = -1000.0  # air outside the body and in the rectal tube's channel
TEST_PELVIS_MM = 18.0  # test scale: slices below the colon segment for femoral heads, bladder

# ---- body (per patient) ----------------------------------------------------------------------

BODY = {
    # semi-axis x (mm), y as a fraction of x, subcutaneous fat and muscle layer thickness (mm)
    "paper": {
        "ax_mm": (140.0, 168.0),
        "ay_frac": (0.68, 0.80),
        "subq_mm": (10.0, 25.0),
        "muscle_mm": (6.0, 10.0),
    },
    "test": {"ax_mm": (54.0, 62.0), "ay_frac": (0.78, 0.86), "subq_mm": (4.0, 7.0), "muscle_mm": (2.5, 4.0)},
}
BODY_WOBBLE = (0.02, 0.05)  # relative amplitude of the outline's slow change along z
BODY_WOBBLE_LEN_MM = (150.0, 300.0)  # its wavelength along z

#: attenuation of the tissues (HU), drawn per patient (Lambert 2016 wall 30-50, fat -190..-30)
TISSUE_HU = {
    "soft": (35.0, 55.0),
    "fat": (-115.0, -85.0),
    "wall": (30.0, 50.0),
    "muscle": (45.0, 60.0),
    "lung": (-880.0, -820.0),
}
FAT_FRACTION = (0.3, 0.5)  # of the textured organ/fat interior
TEXTURE_WAVELENGTH_MM = (25.0, 70.0)  # of the six plane waves of the interior's texture
TEXTURE_WAVES = 6
SOFT_TEXTURE_HU = 8.0  # amplitude of the soft-tissue texture
LUNG_TEXTURE_HU = 25.0  # amplitude of the lung texture

# ---- colon (per patient) ---------------------------------------------------------------------

COLON = {
    # lumen radius (mm; distended lumen 15-30 mm), gap between loops (mm), pericolic fat band (mm),
    # control-point jitter (x, y, z; mm), polyp/diverticulum margin from the blind ends (mm)
    "paper": {
        "radius_mm": (12.0, 30.0),
        "loop_gap_mm": 8.0,
        "fat_band_mm": (4.0, 9.0),
        "jitter_mm": (7.0, 6.0, 8.0),
        "end_margin_mm": 25.0,
    },
    "test": {
        "radius_mm": (12.0, 19.0),
        "loop_gap_mm": 7.0,
        "fat_band_mm": (2.0, 4.0),
        "jitter_mm": (2.5, 2.0, 2.0),
        "end_margin_mm": 14.0,
    },
}
P_TEST_FLIP = 0.5  # test scale: the segment mirrored left-right
COLON_ATTEMPTS = 25  # perturbations tried for a course with clearance between loops
RADIUS_SCALE = (0.9, 1.1)  # per-patient factor on the course's base radii
RADIUS_JITTER_MM = 1.5  # SD of each control point's radius
CALIBRE_WAVES = 3  # slow sinusoidal variations of the radius along the colon
CALIBRE_WAVELENGTH_MM = (60.0, 200.0)
CALIBRE_AMPLITUDE_MM = (0.8, 2.0)
WALL_MM = (1.5, 2.5)

#: haustral folds (Lambert 2016; folds are 1-3 mm thick, 3-10 mm high, every 20-40 mm)
FOLD = {
    "first_mm": (12.0, 30.0),  # arclength of the first fold
    "spacing_mm": (20.0, 40.0),
    "end_margin_mm": 12.0,  # none closer than this to the far end
    "p_tall": 0.25,  # tall thin folds
    "height_mm": (3.0, 8.0),
    "tall_height_mm": (8.0, 12.0),
    "thickness_mm": (2.0, 4.0),
    "tall_thickness_mm": (1.5, 2.5),
    "max_height_frac": 0.45,  # of the local radius
    "crest_wiggle": (0.0, 0.25),  # relative rise and fall of the crest along the arc (knobs)
    "wiggle_cycles": (2.0, 5.0),  # half-periods of the crest's rise and fall over the arc
    "arc_deg": (120.0, 270.0),
}
#: thin oblique folds, drawn after the polyps from the extras' stream
THIN_FOLD = {"p": 0.35, "thickness_mm": (1.0, 2.0), "tilt_rad": (0.15, 0.5)}

# ---- polyps and other lesions (per patient) --------------------------------------------------

POLYP = {
    "p_on_fold": 0.25,  # of polyps <= on_fold_max_mm (Lambert 2016: 9 of 39 on folds)
    "on_fold_max_mm": 15.0,
    "on_fold_arc": (0.35, 0.65),  # position along the fold's arc
    "attempts": 400,
    "max_room_frac": 0.6,  # a polyp never fills more than this of the local radius
    "flat_height_mm": (1.0, 2.5),  # flat: raised < 3 mm
    "sessile_ratio": (0.42, 0.12, 0.3, 0.8),  # height/width: mean, SD, clip (Summers 2009)
    "mass_ratio": (0.3, 0.45),  # height/width of sessile masses
    "stalk_mm": (3.0, 10.0),
    "head_frac": 0.45,  # pedunculated head: semi-axis along the stalk / D
    "stalk_radius": (0.22, 1.2, 3.5),  # radius / D, clipped to (mm)
    "clash_gap_mm": 4.0,  # clearance between two polyps' footprints
    "hu": (53.0, 24.0, 5.0, 110.0),  # mean, SD, clip (Lambert 2016: 53 +- 24)
    "bound_margin_mm": 3.0,
}
#: lobules of sessile polyps >= 10 mm (1-3) and masses (4-8): balls of radius frac * D
LOBULES = {
    "min_diameter_mm": 10.0,
    "n": (1, 4),
    "n_mass": (4, 9),
    "radius_frac": (0.12, 0.22),
    "radius_mm": (2.5, 6.0),
    "offset_frac": (0.0, 0.32),
}
DIVERTICULA = {"n": {"paper": (3, 11), "test": (0, 3)}, "radius_mm": (1.5, 4.0), "sigmoid_frac": (0.15, 0.4)}
#: fatty wall bumps: the ileocecal valve (paper scale, near the caecum) and lipomas
ICV = {"from_end_mm": 45.0, "diameter_mm": (20.0, 28.0), "hu": (-60.0, -20.0)}
LIPOMA = {"n_paper": (0, 3), "p_test": 0.3, "diameter_mm": (6.0, 16.0), "hu": (-110.0, -70.0)}
BUMP_HEIGHT_RATIO = (0.3, 0.45)
#: other air the lumen segmentation must not take
SMALL_BOWEL = {
    "n": (0, 3),
    "radii_mm": ((5.0, 10.0), (5.0, 12.0), (5.0, 12.0)),  # (z, y, x) semi-axes at test scale
    "paper_factor": 1.6,
    "y_frac": (-0.6, 0.4),  # centre, as a fraction of the body's semi-axes (anterior is -y)
    "x_frac": (-0.6, 0.6),
}
RECTAL_TUBE = {
    "tip_mm": 25.0,
    "length_mm": 120.0,
    "r_out_mm": 3.5,
    "r_in_mm": 2.0,
    "bulb_mm": 6.0,
    "hu": (80.0, 200.0),
}

# ---- what real CT has besides the colon (per patient) ----------------------------------------

#: clearance of bones and organs from the colon wall (mm)
ORGAN_MARGIN_MM = {"paper": 4.0, "test": 2.5}
ORGAN_SIZE = {"paper": 1.0, "test": 0.4}  # test scale: a body about 0.4 times the size
#: bone (cortical bone is quoted at 1000-1900 HU, vertebral trabecular at 100-400 HU; the upper
#: range is harder)
BONE_HU = {
    "cortex": (1000.0, 1500.0),
    "marrow": (300.0, 700.0),
    "rib_marrow": (250.0, 400.0),
    "femur_marrow": (-60.0, 40.0),  # the shaft beside a prosthesis (fatty marrow)
    "disc": 85.0,
}
P_PROSTHESIS = 0.25
METAL_HU = 12000.0  # steel or CoCr on an extended scale; the 12-bit image saturates at 3071
P_BLADDER_CONTRAST = 0.75  # excreted iodinated contrast
BLADDER_HU = {"contrast": (300.0, 1000.0), "urine": (5.0, 15.0)}
P_STOMACH_TEST = 0.5  # the test scale has a stomach when it fits, in half the patients
STOMACH = {"gas_fraction": (0.3, 0.6), "fluid_hu": (5.0, 30.0)}
AORTA_HU = (35.0, 50.0)
CALCIFICATION = {"n": (3, 9), "radius_mm": (1.5, 3.0), "hu": (500.0, 1000.0), "along": (0.0, 0.6)}

# ---- acquisition (per dataset) ---------------------------------------------------------------

#: ACRIN 6664: 0.6-0.9 mm pixels, 0.6-1.5 mm slices; the seed paper 0.64-0.88 mm, 1.5 mm
ACQUISITION = {
    "paper": {
        "pixel_mm": (0.6, 0.9),
        "slice_mm": (1.0, 1.5),
        "n_xy": 512,
        "z_cover_mm": (440.0, 490.0),
        "n_slices": (300, 450),
        "n_slices_fixed": (160, 1000),  # at a fixed slice spacing (slice_mm)
    },
    "test": {
        "pixel_mm": (1.0, 1.3),
        "slice_mm": (1.0, 1.5),
        "n_xy": (96, 128),
        "z_cover_mm": (84.0, 95.0),
        "n_slices": (64, 112),
        "n_slices_fixed": (32, 400),
    },
}
PSF_MM = (0.6, 1.0)  # Gaussian PSF sigma (Karadi 1999; Summers' insertion studies)
NOISE_HU = {"air": (15.0, 25.0), "tissue": (28.0, 40.0)}  # SD (Zhu 2011: ~24 and ~39 at low dose)
NOISE_CORR_VOX = (0.4, 0.7)  # in-plane Gaussian correlation of the noise (voxels)
HU_RANGE = (-1024, 3071)  # 12-bit CT scale of the written image

# ---- pose, fluid and stool (per dataset) -----------------------------------------------------

PRONE = {
    "turn_rad": 0.12,  # about the long axis: pi +- this
    "tilt_rad": 0.05,
    "shift_mm": (6.0, 5.0, 5.0),  # +- per axis (z, y, x)
    "deform_mm": (0.8, 1.6),  # amplitude of each of the sinusoids
    "deform_wavelength_mm": {"paper": (120.0, 250.0), "test": (60.0, 120.0)},
    "head_swing": 0.6,  # pedunculated heads: weight of gravity on the stalk's axis
}
ORIGIN_JITTER_MM = 3.0  # the body off the centre of the field of view, in y and x
P_TAGGED = 0.5  # of datasets with oral tagging
LUMEN_AIR_HU = (-1005.0, -990.0)
#: fluid: AMC tagging phantom (AJR 2008) 300-1040 HU tagged
FLUID_HU = {"tagged": (350.0, 900.0), "untagged": (2.0, 18.0)}
POOLS = {
    "n": {"paper": (2, 6), "test": [0, 1, 1, 2]},  # paper: a range; test: a choice
    "max_len_mm": {"paper": 250.0, "test": 70.0},
    "depth_frac": (0.15, 0.45),  # of the lumen diameter
}
STOOL = {
    "n": {"paper": (6, 16), "test": (1, 4)},
    "end_margin_mm": {"paper": 20.0, "test": 12.0},
    "attempts": 300,
    "diameter_mm": (4.0, 15.0),
    "max_radius_frac": 0.9,  # diameter at most this times the local radius
    "sink": 0.6,  # centre this many stool radii inside the wall
    "spread_rad": 0.4,  # SD of its angle about the dependent direction
    "lobes": 4,
    "lobe_amp": (-0.25, 0.3),
    "pockets": (1, 4),
    "pocket_offset": (0.0, 0.45),  # of the stool radius
    "pocket_radius_mm": 0.8,  # a pocket's radius is drawn in 0.8 .. 0.8 + 0.3 x the stool radius
    "pocket_radius_frac": 0.3,
    "pocket_hu": -900.0,
    "p_tagged": 0.5,  # in tagged datasets
    "hu": {"tagged": (400.0, 900.0), "untagged": (-60.0, 30.0)},
}
#: the table and the reconstruction field of view (per dataset)
TABLE = {
    "gap_mm": (0.5, 2.0),
    "thick_mm": {"paper": (40.0, 60.0), "test": (8.0, 12.0)},
    "shell_mm": {"paper": 2.0, "test": 1.5},
    "shell_hu": (150.0, 300.0),  # carbon fibre
    "core_hu": (-960.0, -900.0),  # foam
}
FOV = {
    "p_padded": 0.6,  # padded outside the reconstruction circle
    "p_full": 0.4,  # ... of which (as a fraction of all datasets) the circle fits the image
    "truncating_radius": (0.9, 0.97),  # the others: radius as a fraction of the body's semi-axis
    "pad_hu": [-3024.0, -2000.0],  # GE and Siemens padding values
}
#: metal streaks through a prosthesis's head (painted, not reconstructed)
STREAKS = {
    "n": (4, 8),
    "amp_hu": (300.0, 900.0),
    "width_mm": (0.8, 1.5),
    "decay_mm": {"paper": 60.0, "test": 20.0},
    "taper_mm": 3.0,
}

# ---- the stress variant (dataset_spec(..., stress=True), ``ctc-cad synth --stress``) ---------

#: Stool cues a classifier could learn from the generator instead of from anatomy, weakened:
#: no air pockets in stool; untagged stool drawn from the polyps' attenuation (mean, SD, clip,
#: as POLYP["hu"]) instead of STOOL["hu"]["untagged"]; of the stool tagged by default only this
#: share stays tagged (0.5 x 0.3: 15 % of the stool of a tagged dataset instead of 50 %). The
#: stool's position, size and shape, and everything else in the dataset, are the default's.
STRESS = {"p_keep_tagged": 0.3, "untagged_hu": POLYP["hu"]}
