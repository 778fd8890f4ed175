"""The MOE's parameters: each silicone finger (geometry, meshes, material, tendons) and the
two-finger hand with its solver's settings (`moecare_tasks.moe.moe_model` builds and solves
it)."""

from __future__ import annotations

from dataclasses import dataclass, field

from moecare_tasks.moe.newton import NewtonParams


@dataclass(frozen=True)
class FingerParams:
    """One silicone finger (Ecoflex 00-30 by default).

    Attributes:
        width_m: cross-section size across (m).
        length_m: base to tip (m).
        roundness: cross-section from square (0) to disk (1).
        rounded_tip: shrink and dome the last width/2 of the finger.
        coarse_cells_across / coarse_cells_along: tetrahedral grid cells (mechanics; even across).
        fine_cells_across / fine_cells_along: surface grid cells (rendering, labels; even across).
        n_markers: red markers on the -y face, spread over marker_span (fractions of length).
        youngs_modulus_pa, poisson_ratio, density_kg_m3: silicone.
        tendon_offset_m: distance of the four tendon channels from the centre line (m).
        tendon_anchor_m: height of the tendon anchors (tip ends of the channels) above the base.
        tendon_stiffness_n_m: axial stiffness of the taut cable (penalty on its length), N/m.
        spool_radius_m: servo spool radius (tendon displacement = radius x servo angle), m.
    """

    width_m: float = 0.018
    length_m: float = 0.080
    roundness: float = 0.85
    rounded_tip: bool = True
    coarse_cells_across: int = 4
    coarse_cells_along: int = 14
    fine_cells_across: int = 6
    fine_cells_along: int = 24
    n_markers: int = 7
    marker_span: tuple[float, float] = (0.15, 0.92)
    youngs_modulus_pa: float = 85e3
    poisson_ratio: float = 0.47
    density_kg_m3: float = 1070.0
    tendon_offset_m: float = 0.005
    tendon_anchor_m: float = 0.072
    tendon_stiffness_n_m: float = 3e4
    spool_radius_m: float = 0.005


@dataclass(frozen=True)
class MoeParams:
    """The two-finger MOE and its solver.

    Attributes:
        finger: each finger's parameters (both fingers are identical).
        finger_spacing_m: distance between the finger centre lines (m).
        gravity: include the silicone's weight.
        gravity_m_s2: gravity in the MOE frame (m/s^2) unless a solve passes its own; the
            default has the fingers hanging straight down.
        contact_stiffness_pa_m: rigid contact penalty (pressure per metre of penetration), Pa/m.
        contact_onset_m: the rigid contact penalty starts this far off the surface (smooth
            onset for Newton); pressed vertices rest up to about this far from it, m.
        friction_slip_m: a vertex with friction sticks (elastically) until it has slid this
            far over the object, then slides (see fem.LaggedFriction), m.
        label_tolerance_m: contact label distance tolerance (m), see the module docstring.
        newton: solver settings.
        free_cache_size: free (contact-free) shapes kept per tendon state.
        free_grid_step_m: a solve without a warm start begins from the free shape at the
            nearest point of a lazily built grid of tendon pairs with this spacing (each grid
            shape solved from its neighbour towards zero, so results do not depend on the
            order of earlier solves), m.
    """

    finger: FingerParams = field(default_factory=FingerParams)
    finger_spacing_m: float = 0.030
    gravity: bool = True
    gravity_m_s2: tuple[float, float, float] = (0.0, 0.0, 9.81)
    contact_stiffness_pa_m: float = 1e9
    contact_onset_m: float = 0.0002
    friction_slip_m: float = 0.0001
    label_tolerance_m: float = 0.0005
    newton: NewtonParams = field(default_factory=NewtonParams)
    free_cache_size: int = 256
    free_grid_step_m: float = 0.0005
