"""The Rosenbrock methods' coefficients (tables of data; `mole_jax._rosenbrock` holds the
solvers that step with them): `RosenbrockTableau` and the tableaus of ROS3, Rodas4P and
Rodas4P2, as their authors publish them.
"""

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class RosenbrockTableau:
    """Coefficients of an ``s``-stage Rosenbrock method (KPP convention).

    ``a`` and ``c`` are strictly lower triangular ``(s, s)``; ``m`` the solution weights;
    ``e`` the error-estimate weights; ``alpha`` the stage times; ``gamma`` the row sums
    ``gamma_i`` of the method's ``Gamma`` matrix (``gamma[0]`` is its diagonal);
    ``new_f[i]`` whether stage ``i`` evaluates ``f`` anew (else it reuses stage ``i-1``'s).
    """

    a: np.ndarray
    c: np.ndarray
    m: np.ndarray
    e: np.ndarray
    alpha: np.ndarray
    gamma: np.ndarray
    new_f: tuple[bool, ...]
    order: int
    error_order: int
    #: Rows of the dense-output matrix (Hairer & Wanner's ``d_ij``), or None for the cubic
    #: Hermite interpolant (one extra evaluation of ``f`` per step).
    dense: np.ndarray | None = None

    @property
    def stages(self) -> int:
        return len(self.m)


def _lower(values, s):
    """KPP's row-wise packed strictly-lower-triangular storage to an ``(s, s)`` array."""
    out = np.zeros((s, s))
    k = 0
    for i in range(1, s):
        for j in range(i):
            out[i, j] = values[k]
            k += 1
    return out


# Sandu et al. (1997), Atmos. Environ. 31, 3459: L-stable, order 3 with an embedded
# order-2 estimate, 3 stages and 2 evaluations of f.
_ROS3 = RosenbrockTableau(
    a=_lower([1.0, 1.0, 0.0], 3),
    c=_lower(
        [
            -0.10156171083877702091975600115545e01,
            0.40759956452537699824805835358067e01,
            0.92076794298330791242156818474003e01,
        ],
        3,
    ),
    m=np.array(
        [
            1.0,
            0.61697947043828245592553615689730e01,
            -0.42772256543218573326238373806514,
        ]
    ),
    e=np.array(
        [
            0.5,
            -0.29079558716805469821718236208017e01,
            0.22354069897811569627360909276199,
        ]
    ),
    alpha=np.array([0.0, 0.43586652150845899941601945119356, 0.43586652150845899941601945119356]),
    gamma=np.array(
        [
            0.43586652150845899941601945119356,
            0.24291996454816804366592249683314,
            0.21851380027664058511513169485832e01,
        ]
    ),
    new_f=(True, True, False),
    order=3,
    error_order=3,
)


def _rodas4_family(a5, c, c234, d, h):
    """A 6-stage stiffly accurate Rodas4-type tableau from Hairer & Wanner's coefficients.

    ``a5`` are ``a_51..a_54`` (the last two stages restart from stage 5's state),
    ``c`` the 15 packed ``C_ij``, ``c234`` the stage times ``c_2..c_4``, ``d`` the
    ``gamma_1..gamma_4`` row sums and ``h`` the two dense-output rows.
    """
    a21, a31, a32, a41, a42, a43 = a5[:6]
    a51, a52, a53, a54 = a5[6:]
    a = _lower([a21, a31, a32, a41, a42, a43, a51, a52, a53, a54, a51, a52, a53, a54, 1.0], 6)
    return RosenbrockTableau(
        a=a,
        c=_lower(c, 6),
        m=np.array([a51, a52, a53, a54, 1.0, 1.0]),
        e=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
        alpha=np.array([0.0, *c234, 1.0, 1.0]),
        gamma=np.array([*d, 0.0, 0.0]),
        new_f=(True,) * 6,
        order=4,
        error_order=4,
        dense=np.array([list(h[0]) + [0.0], list(h[1]) + [0.0]]),
    )


# Steinebach (1995), Rodas4P as in Hairer & Wanner's RODAS with the coefficients that
# avoid order reduction on Prothero-Robinson problems (OrdinaryDiffEq.jl's tableau).
_RODAS4P = _rodas4_family(
    a5=[
        3.0,
        1.831036793486759,
        0.4955183967433795,
        2.304376582692669,
        -0.05249275245743001,
        -1.176798761832782,
        -7.170454962423024,
        -4.741636671481785,
        -16.31002631330971,
        -1.062004044111401,
    ],
    c=[
        -12.0,
        -8.791795173947035,
        -2.207865586973518,
        10.81793056857153,
        6.780270611428266,
        19.53485944642410,
        34.19095006749676,
        15.49671153725963,
        54.74760875964130,
        14.16005392148534,
        34.62605830930532,
        15.30084976114473,
        56.99955578662667,
        18.40807009793095,
        -5.714285714285717,
    ],
    c234=[0.75, 0.21, 0.63],
    d=[0.25, -0.5, -0.0235040000000000, -0.0362000000000000],
    h=[
        [25.09876703708589, 11.62013104361867, 28.49148307714626, -5.664021568594133, 0.0],
        [
            1.638054557396973,
            -0.7373619806678748,
            8.477918219238990,
            15.99253148779520,
            -1.882352941176471,
        ],
    ],
)


# Steinebach (2020), Rodas4P2: Rodas4P's structure with coefficients that also keep order
# on index-1 problems with a stiff driven mode (OrdinaryDiffEq.jl's tableau).
_RODAS4P2 = _rodas4_family(
    a5=[
        3.000000000000000,
        0.906377755268814,
        -0.189707390391685,
        3.758617027739064,
        1.161741776019525,
        -0.849258085312803,
        7.089566927282776,
        4.573591406461604,
        -8.423496976860259,
        -0.959280113459775,
    ],
    c=[
        -12.00000000000000,
        -6.354581592719008,
        0.338972550544623,
        -8.575016317114033,
        -7.606483992117508,
        12.224997650124820,
        -5.888975457523102,
        -8.157396617841821,
        24.805546872612922,
        12.790401512796979,
        -4.408651676063871,
        -6.692003137674639,
        24.625568527593117,
        16.627521966636085,
        -5.714285714285718,
    ],
    c234=[0.750000000000000, 0.321448134013046, 0.519745732277726],
    d=[0.250000000000000, -0.500000000000000, -0.189532918363016, 0.085612108792769],
    h=[
        [
            -5.323528268423303,
            -10.042123754867493,
            17.175254928256965,
            -5.079931171878093,
            -0.016185991706112,
        ],
        [
            6.984505741529879,
            6.914061169603662,
            -0.849178943070653,
            18.104410789349338,
            -3.516963011559032,
        ],
    ],
)
