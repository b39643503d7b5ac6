"""The fixed vocabulary of FACS+: landmarks, regions, the 36 actuators, groups, AUs, expressions.

Everything here is a contract of ``DESIGN.md`` (names, order, sides) and is shared by the solver,
the Blender layer, the CSV writer and the analysis.  Sides always mean the *subject's* left/right
(``_l`` = +x in the model frame, the right-hand side of a frontal image).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: The 14 placement landmarks (Figure 5-1), in CSV order.
LANDMARK_NAMES: tuple[str, ...] = (
    "eye_outer_l", "eye_inner_l", "eye_outer_r", "eye_inner_r",
    "brow_inner_l", "brow_outer_l", "brow_inner_r", "brow_outer_r",
    "nose_tip", "mouth_corner_l", "mouth_corner_r",
    "lip_upper_mid", "lip_lower_mid", "chin",
)

#: The 80 regions of Platt and Badler's face (thesis Appendix A), index = region number.
REGION_NAMES: tuple[str, ...] = (
    "ABOVE-FOREHEAD-CENTRAL",
    "ABOVE-FOREHEAD-LATERAL-LEFT",
    "ABOVE-FOREHEAD-LATERAL-RIGHT",
    "ABOVE-UPPER-LIP-CENTRAL",
    "ABOVE-UPPER-LIP-LATERAL-LEFT",
    "ABOVE-UPPER-LIP-LATERAL-RIGHT",
    "BETWEEN-ABOVE-BROW",
    "BETWEEN-BROW",
    "CHIN-BOSS",
    "FOREHEAD-CENTRAL",
    "FOREHEAD-MEDIAL-LEFT",
    "FOREHEAD-MEDIAL-RIGHT",
    "LEFT-ABOVE-BROW-CENTRAL",
    "LEFT-ABOVE-BROW-LATERAL",
    "LEFT-ABOVE-BROW-MEDIAL",
    "LEFT-BELOW-LOWER-LID",
    "LEFT-BEYOND-EYE-CORNER",
    "LEFT-BEYOND-LIP-CORNER",
    "LEFT-BROW-CENTRAL",
    "LEFT-BROW-LATERAL",
    "LEFT-BROW-MEDIAL",
    "LEFT-EYE-COVER-FOLD-CENTRAL",
    "LEFT-EYE-COVER-FOLD-LATERAL",
    "LEFT-INFRAORBITAL-TRIANGLE-ABOVE-NASOLABIAL-FURROW",
    "LEFT-INFRAORBITAL-TRIANGLE-CENTRAL",
    "LEFT-INFRAORBITAL-TRIANGLE-LATERAL",
    "LEFT-INFRAORBITAL-TRIANGLE-MEDIAL",
    "LEFT-INSIDE-NASOLABIAL-FURROW",
    "LEFT-LIP-CORNER",
    "LEFT-LOWER-LID",
    "LEFT-NOSTRIL-WING",
    "LEFT-OUTER-CHEEK-LOWER",
    "LEFT-TEMPLE",
    "LEFT-OUTER-CHEEK-UPPER",
    "LEFT-SIDE-OF-CHIN",
    "LEFT-SIDE-OF-NOSE",
    "LOWER-LIP-CENTRAL",
    "LOWER-LIP-LATERAL-LEFT",
    "LOWER-LIP-LATERAL-RIGHT",
    "LOWER-LIP-MEDIAL-LEFT",
    "LOWER-LIP-MEDIAL-RIGHT",
    "NOSE-RIDGE",
    "NOSE-STRUT",
    "NOSE-TIP",
    "RIGHT-ABOVE-BROW-CENTRAL",
    "RIGHT-ABOVE-BROW-LATERAL",
    "RIGHT-ABOVE-BROW-MEDIAL",
    "RIGHT-BELOW-LOWER-LID",
    "RIGHT-BEYOND-EYE-CORNER",
    "RIGHT-BEYOND-LIP-CORNER",
    "RIGHT-BROW-CENTRAL",
    "RIGHT-BROW-LATERAL",
    "RIGHT-BROW-MEDIAL",
    "RIGHT-EYE-COVER-FOLD-CENTRAL",
    "RIGHT-EYE-COVER-FOLD-LATERAL",
    "RIGHT-INFRAORBITAL-TRIANGLE-ABOVE-NASOLABIAL-FURROW",
    "RIGHT-INFRAORBITAL-TRIANGLE-CENTRAL",
    "RIGHT-INFRAORBITAL-TRIANGLE-LATERAL",
    "RIGHT-INFRAORBITAL-TRIANGLE-MEDIAL",
    "RIGHT-INSIDE-NASOLABIAL-FURROW",
    "RIGHT-LIP-CORNER",
    "RIGHT-LOWER-LID",
    "RIGHT-NOSTRIL-WING",
    "RIGHT-TEMPLE",
    "RIGHT-OUTER-CHEEK-LOWER",
    "RIGHT-OUTER-CHEEK-UPPER",
    "RIGHT-SIDE-OF-CHIN",
    "RIGHT-SIDE-OF-NOSE",
    "ROOT-OF-NOSE",
    "UNDER-CHIN",
    "UNDER-LOWER-LIP-CENTRAL",
    "UNDER-LOWER-LIP-LATERAL-LEFT",
    "UNDER-LOWER-LIP-LATERAL-RIGHT",
    "UNDER-LOWER-LIP-MEDIAL-LEFT",
    "UNDER-LOWER-LIP-MEDIAL-RIGHT",
    "UPPER-LIP-CENTRAL",
    "UPPER-LIP-LATERAL-LEFT",
    "UPPER-LIP-LATERAL-RIGHT",
    "UPPER-LIP-MEDIAL-LEFT",
    "UPPER-LIP-MEDIAL-RIGHT",
)

#: The seven muscle groups of Figures 6-6 and 6-7.
GROUP_NAMES: dict[int, str] = {
    1: "lip corner up",
    2: "upper lip",
    3: "lip down",
    4: "cheek & chin",
    5: "mouth sphincter",
    6: "jaw",
    7: "eyes & brows",
}


@dataclass(frozen=True)
class ActuatorSpec:
    """One row of DESIGN.md's actuator table (the geometry lives in ``facemodel``)."""

    id: str          # e.g. "zygomatic_major_l"
    muscle: str      # e.g. "zygomatic_major"
    side: str        # "l", "r" or "" (midline)
    aus: tuple[str, ...]
    group: int


_BILATERAL: tuple[tuple[str, tuple[str, ...], int], ...] = (
    ("frontalis_medial", ("AU1",), 7),
    ("frontalis_lateral", ("AU2",), 7),
    ("corrugator_supercilii", ("AU4",), 7),
    ("depressor_supercilii", ("AU4",), 7),
    ("orbicularis_oculi_orbital", ("AU6",), 7),
    ("orbicularis_oculi_palpebral", ("AU7",), 7),
    ("levator_labii_alaeque_nasi", ("AU9",), 2),
    ("levator_labii_superioris", ("AU10",), 2),
    ("zygomatic_minor", ("AU11",), 1),
    ("zygomatic_major", ("AU12",), 1),
    ("levator_anguli_oris", ("AU13",), 1),
    ("buccinator", ("AU14",), 4),
    ("risorius", ("AU20",), 1),
    ("depressor_anguli_oris", ("AU15",), 3),
    ("depressor_labii_inferioris", ("AU16", "AU25"), 3),
    ("orbicularis_oris_upper", ("AU23", "AU18", "AU22", "AU24"), 5),
    ("orbicularis_oris_lower", ("AU23", "AU18", "AU22", "AU24"), 5),
)


def _build_actuators() -> tuple[ActuatorSpec, ...]:
    rows = []
    for muscle, aus, group in _BILATERAL:
        for side in ("l", "r"):
            rows.append(ActuatorSpec(f"{muscle}_{side}", muscle, side, aus, group))
    rows.append(ActuatorSpec("mentalis", "mentalis", "", ("AU17",), 4))
    rows.append(ActuatorSpec("jaw_drop", "jaw_drop", "", ("AU26", "AU27"), 6))
    return tuple(rows)


#: The 36 actuators in the contract order (``_l`` then ``_r`` per bilateral muscle, then
#: ``mentalis``, then ``jaw_drop``).
ACTUATORS: tuple[ActuatorSpec, ...] = _build_actuators()
ACTUATOR_IDS: tuple[str, ...] = tuple(a.id for a in ACTUATORS)
ACTUATOR_INDEX: dict[str, int] = {a: i for i, a in enumerate(ACTUATOR_IDS)}
N_ACTUATORS = len(ACTUATORS)

#: Actuation unit (DESIGN.md): 1.0 moves the insertion 10 mm in the static response; jaw 15 degrees.
ACTUATION_UNIT_MM = 10.0
JAW_UNIT_DEG = 15.0
#: Working range of actuations and of the shape keys' sliders.
ACTUATION_RANGE = (-0.5, 1.5)


def mirror_actuator(actuator_id: str) -> str:
    """The id of the same muscle on the other side (midline actuators map to themselves)."""
    if actuator_id.endswith("_l"):
        return actuator_id[:-2] + "_r"
    if actuator_id.endswith("_r"):
        return actuator_id[:-2] + "_l"
    return actuator_id


#: Bilateral actuators that are parts of one anatomical muscle (the frontalis' medial and lateral
#: bellies, the orbicularis oculi's orbital and palpebral parts, the orbicularis oris' upper and
#: lower halves), e.g. for a prior shared by a muscle's parts (``EstimatorOptions.sparsity_groups``).
MUSCLE_PARTS: tuple[tuple[str, ...], ...] = (
    ("frontalis_medial", "frontalis_lateral"),
    ("orbicularis_oculi_orbital", "orbicularis_oculi_palpebral"),
    ("orbicularis_oris_upper", "orbicularis_oris_lower"),
)


def group_matrix() -> np.ndarray:
    """(7, 36) averaging matrix: row g-1 is the mean over the members of group g (Fig. 6-6)."""
    G = np.zeros((len(GROUP_NAMES), N_ACTUATORS))
    for j, a in enumerate(ACTUATORS):
        G[a.group - 1, j] = 1.0
    return G / G.sum(axis=1, keepdims=True)


# --- FACS action units -------------------------------------------------------------------------
#: AUs reported in the CSV (``au_AUxx``), each from the muscles the table maps to it.
AU_NAMES: tuple[str, ...] = (
    "AU01", "AU02", "AU04", "AU06", "AU07", "AU09", "AU10", "AU11", "AU12", "AU13",
    "AU14", "AU15", "AU16", "AU17", "AU20", "AU23", "AU25", "AU26",
)
_AU_SOURCES: dict[str, tuple[str, ...]] = {
    "AU01": ("frontalis_medial",), "AU02": ("frontalis_lateral",),
    "AU04": ("corrugator_supercilii", "depressor_supercilii"),
    "AU06": ("orbicularis_oculi_orbital",), "AU07": ("orbicularis_oculi_palpebral",),
    "AU09": ("levator_labii_alaeque_nasi",), "AU10": ("levator_labii_superioris",),
    "AU11": ("zygomatic_minor",), "AU12": ("zygomatic_major",), "AU13": ("levator_anguli_oris",),
    "AU14": ("buccinator",), "AU15": ("depressor_anguli_oris",),
    "AU16": ("depressor_labii_inferioris",), "AU17": ("mentalis",), "AU20": ("risorius",),
    "AU23": ("orbicularis_oris_upper", "orbicularis_oris_lower"),
    "AU25": ("depressor_labii_inferioris",), "AU26": ("jaw_drop",),
}
#: Actuation that counts as the maximum FACS intensity (E = 5).
AU_FULL_ACTUATION = 1.0


def au_matrix() -> np.ndarray:
    """(n_AU, 36) averaging matrix over each AU's source actuators (both sides)."""
    A = np.zeros((len(AU_NAMES), N_ACTUATORS))
    for i, au in enumerate(AU_NAMES):
        for j, a in enumerate(ACTUATORS):
            if a.muscle in _AU_SOURCES[au]:
                A[i, j] = 1.0
    return A / A.sum(axis=1, keepdims=True)


def au_intensities(actuations: np.ndarray) -> np.ndarray:
    """FACS intensities 0-5 from actuations (..., 36).

    ``au = clip(5 * mean(max(a, 0)) / AU_FULL_ACTUATION, 0, 5)`` over the AU's source muscles on
    both sides: only contraction counts, and an actuation of 1.0 (10 mm insertion travel) is E.
    """
    a = np.maximum(np.asarray(actuations, dtype=np.float64), 0.0)
    return np.clip(5.0 * (a @ au_matrix().T) / AU_FULL_ACTUATION, 0.0, 5.0)


# --- Expression library ------------------------------------------------------------------------
#: Actuation sets of the FACS prototypes (DESIGN.md).  Bilateral entries apply to both sides.
EXPRESSION_LIBRARY: dict[str, dict[str, float]] = {
    # AU6 + AU12 (+AU25)
    "smile": {"zygomatic_major": 1.0, "orbicularis_oculi_orbital": 0.4,
              "depressor_labii_inferioris": 0.2},
    # AU1 + AU2 + AU26 (+AU25)
    "surprise": {"frontalis_medial": 0.8, "frontalis_lateral": 0.8, "jaw_drop": 0.6,
                 "depressor_labii_inferioris": 0.2},
    # AU1 + AU2
    "raise_brow": {"frontalis_medial": 1.0, "frontalis_lateral": 1.0},
    # AU4 + AU7 + AU23
    "anger": {"corrugator_supercilii": 0.8, "depressor_supercilii": 0.6,
              "orbicularis_oculi_palpebral": 0.6, "orbicularis_oris_upper": 0.5,
              "orbicularis_oris_lower": 0.5},
    # AU9 + AU10 + AU15 + AU16
    "disgust": {"levator_labii_alaeque_nasi": 0.8, "levator_labii_superioris": 0.6,
                "depressor_anguli_oris": 0.5, "depressor_labii_inferioris": 0.4},
    # AU1 + AU4 + AU15
    "sad": {"frontalis_medial": 0.6, "corrugator_supercilii": 0.5, "depressor_anguli_oris": 0.7},
    # AU1 + AU2 + AU4 + AU7 + AU20 + AU26
    "fear": {"frontalis_medial": 0.7, "frontalis_lateral": 0.5, "corrugator_supercilii": 0.4,
             "orbicularis_oculi_palpebral": 0.4, "risorius": 0.7, "jaw_drop": 0.3},
}
EXPRESSION_NAMES: tuple[str, ...] = tuple(EXPRESSION_LIBRARY)


def expression_actuations(name: str, scale: float = 1.0) -> np.ndarray:
    """The 36-vector of a library expression (bilateral muscles on both sides)."""
    if name not in EXPRESSION_LIBRARY:
        raise ValueError(f"unknown expression {name!r}; expected one of {', '.join(EXPRESSION_NAMES)}")
    a = np.zeros(N_ACTUATORS)
    for muscle, value in EXPRESSION_LIBRARY[name].items():
        for j, spec in enumerate(ACTUATORS):
            if spec.muscle == muscle:
                a[j] = value * scale
    return a
