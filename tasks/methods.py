"""Estimator names of the public contract (``--methods``) and their parameters.

``kernel``, ``paraboloid``, ``quadratic``, ``spline`` (one patch fit each, default radius 5 mm),
``two-stage`` (bicubic spline 5 mm, quadratic 3 mm where the fit error is too large) and
``two-stage-spline`` (spline 5 mm, then spline 3 mm). A radius suffix selects the paper's
variants: ``spline@3``, ``two-stage@4/3``, ``two-stage@6/3``, ``two-stage-spline@5/3``.

``adaptive`` is the project's own estimator (``tasks.adaptive``: a Gaussian-weighted fit of the
normal field on a per-vertex radius clip(0.8/|k|max, 1, 10) mm, stretched along fold crests);
``adaptive@R`` caps the radius at R mm. ``adaptive-psf`` (``adaptive-psf@R``), the default, is
the same estimator with the scanner's blur undone (``tasks.psf``: the PSF sigma measured from
the CT's edge profile, once per dataset; left uncorrected where it cannot be measured,
``tasks.psf.applied_sigma``; docs/curvature.md).
``normal-fit@R`` is the same fit at one fixed radius R (a candidate kept for the comparison in
docs/curvature.md).
"""

from __future__ import annotations

from dataclasses import dataclass

PATCH_MODELS = ("paraboloid", "quadratic", "spline")
# the paper's kernel and two-stage beside the project's own estimator, adaptive with the
# scanner's blur undone (the only one of ours within 8 % on a 2.5 mm polyp; docs/curvature.md);
# plain adaptive stays available by name
DEFAULT_METHODS = "kernel,two-stage,adaptive-psf"
# The paper's five curves of Fig. 8.
PAPER_METHODS = "kernel,two-stage@4/3,two-stage@5/3,two-stage@6/3,two-stage-spline@5/3"


@dataclass(frozen=True)
class Estimator:
    """One curvature estimator as named on the command line."""

    name: str  # the name given by the user, used as the ``estimator`` coordinate
    kind: str  # "kernel", "patch", "two-stage", "adaptive" or "normal-fit"
    model: str | None = None  # patch model, or the second-stage model for two-stage
    r1: float = 5.0  # patch radius / stage-1 radius / adaptive's largest radius, mm
    r2: float = 3.0  # stage-2 radius in mm
    psf: bool = False  # adaptive only: undo the PSF blur (tasks.psf)

    @property
    def radius_mm(self) -> float:
        """Largest neighbourhood radius this estimator reads (0 for the kernel method)."""
        if self.kind == "adaptive":
            from .adaptive import ADAPTIVE_DEFAULTS, reach_mm

            # the coarse cells reach beyond the largest patch; the PSF correction reads the
            # estimator's own values on a disc of up to r_fine around each seed
            extra = ADAPTIVE_DEFAULTS["r_fine"] if self.psf else 0.0
            return reach_mm(self.r1) + extra
        return 0.0 if self.kind == "kernel" else max(self.r1, self.r2 if self.kind == "two-stage" else 0.0)

    @property
    def vertex_radius_mm(self) -> float:
        """Largest distance this estimator reads mesh vertices at when ``adaptive`` is given
        the whole mesh's coarse cells (``tasks.adaptive.coarse_cells``, as the distributed
        workflow does); :attr:`radius_mm` for every other estimator."""
        if self.kind == "adaptive":
            from .adaptive import vertex_reach_mm

            return vertex_reach_mm(psf=self.psf)
        return self.radius_mm


def _radius(text: str, name: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise ValueError(f"estimator {name!r}: radius {text!r} is not a number") from None
    if not (0.5 <= r <= 20.0):
        raise ValueError(f"estimator {name!r}: radius {r} mm is outside 0.5..20 mm")
    return r


def parse_estimator(name: str) -> Estimator:
    """Parse one estimator name such as ``two-stage@6/3`` or ``spline@3``."""
    name = name.strip()
    base, _, suffix = name.partition("@")
    if base == "kernel":
        if suffix:
            raise ValueError(f"estimator {name!r}: the kernel method takes no radius")
        return Estimator(name, "kernel")
    if base in ("adaptive", "adaptive-psf"):
        from .adaptive import ADAPTIVE_DEFAULTS

        r = _radius(suffix, name) if suffix else ADAPTIVE_DEFAULTS["r_max"]
        if r < ADAPTIVE_DEFAULTS["r_fine"]:
            raise ValueError(
                f"estimator {name!r}: the largest radius must be >= {ADAPTIVE_DEFAULTS['r_fine']} mm"
            )
        return Estimator(name, "adaptive", None, r, r, psf=base == "adaptive-psf")
    if base == "normal-fit":
        r = _radius(suffix, name) if suffix else 3.0
        return Estimator(name, "normal-fit", None, r, r)
    if base in PATCH_MODELS:
        r = _radius(suffix, name) if suffix else 5.0
        return Estimator(name, "patch", base, r, r)
    if base in ("two-stage", "two-stage-spline"):
        r1, r2 = 5.0, 3.0
        if suffix:
            parts = suffix.split("/")
            if len(parts) != 2:
                raise ValueError(f"estimator {name!r}: expected two radii as R1/R2")
            r1, r2 = _radius(parts[0], name), _radius(parts[1], name)
            if r2 >= r1:
                raise ValueError(f"estimator {name!r}: stage-2 radius must be smaller than stage-1")
        second = "quadratic" if base == "two-stage" else "spline"
        return Estimator(name, "two-stage", second, r1, r2)
    raise ValueError(
        f"unknown estimator {name!r}; choose from kernel, adaptive, adaptive-psf, paraboloid, quadratic, spline, "
        "normal-fit, two-stage, two-stage-spline (optionally with @R or @R1/R2)"
    )


def parse_methods(text: str) -> list[Estimator]:
    """Parse a comma-separated ``--methods`` list; names must be unique."""
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ValueError("--methods is empty")
    if len(set(names)) != len(names):
        raise ValueError(f"--methods lists an estimator twice: {text!r}")
    return [parse_estimator(n) for n in names]
