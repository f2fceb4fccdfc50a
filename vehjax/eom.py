r"""Equations of motion as equations: one row per DOF, numeric or in symbols (``vehjax eom``).

Each row is ``M q̈ + K q + C q̇ = K_r u + C_r u̇`` for one DOF, terms grouped by coordinate in the
order of the paper's eq. 2 (inertia, stiffness, damping). Coordinates: ``x_<body>, y_<body>,
z_<body>`` (m) and ``φ_<body>, θ_<body>, ψ_<body>`` (roll, pitch, yaw, rad) with dots for
derivatives; ``u_<channel>`` is the vertical road displacement of a road channel (m).

Numeric rows (:func:`numeric`) come from the JAX assembly (``assemble``, gravity included).
Symbolic rows (:func:`symbolic`) run the *same* assembly functions of ``vehjax.assembly`` on NumPy
object arrays of sympy symbols (see :func:`vehjax.assembly.array_namespace`); there is no second
derivation. sympy is an optional dependency (``pip install 'vehjax[symbolic]'``).

Symbols, named from the model (``b`` a body, ``i`` a mount)::

    m_{b}                       mass (kg)
    I_{b,xx} … I_{b,zz}         inertia block (kg m^2), products with the tensor sign; I_{b,yx} is I_{b,xy}
    x_{b,G}, y_{b,G}, z_{b,G}   CG position (m)
    x_{i}, y_{i}, z_{i}         mount point (m)
    k_{i,x} … k_{i,z}           stiffness along the mount's local axes (N/m)
    c_{i,x} … c_{i,z}           damping along them (N s/m)
    R_{i,11} … R_{i,33}         mount axes: row = local axis, column = vehicle axis

A value that is exactly 0 in the model stays 0 for a product of inertia, a stiffness or damping
component (no such element) and a CG component (positions then measured from the CG, as in the
paper and ``cab6``, so mount positions read as lever arms); identity mount axes stay the identity.
Mount positions are always symbols. Each matrix entry is left as the assembly builds it (a sum of
one term per mount and axis: stiffness times lever-arm products), with sympy's automatic
simplification only, so every mount's contribution stays visible.
"""

from __future__ import annotations

import dataclasses
import unicodedata

import numpy as np

from .extras import needs_extra
from .model import AXES, DOF_SUFFIXES, Model

# A numeric entry at most this fraction of its matrix's largest entry is round-off (e.g. the
# cancelled yaw coupling of a symmetric cab, ~1e-18 relative) and is not printed.
ROUND_OFF = 1e-12

_COORDINATE = dict(zip(DOF_SUFFIXES, ("x", "y", "z", "φ", "θ", "ψ")))
_COORDINATE_LATEX = dict(zip(DOF_SUFFIXES, ("x", "y", "z", r"\varphi", r"\theta", r"\psi")))
_DOTS = ("", "\u0307", "\u0308")  # combining dot above, diaeresis: ẋ, ẍ
_DOTS_LATEX = ("{}", r"\dot{{{}}}", r"\ddot{{{}}}")
LATEX_LINE = 160  # source characters per line of LaTeX output
_SUPERSCRIPT = str.maketrans("0123456789", "⁰¹²³⁴⁵⁶⁷⁸⁹")


def _sympy():
    with needs_extra("symbolic", "symbolic equations need sympy"):
        import sympy
    return sympy


@dataclasses.dataclass(frozen=True)
class Equations:
    """``M q̈ + C q̇ + K q = K_r u + C_r u̇`` of a model: float64 arrays (numeric) or NumPy object
    arrays of sympy expressions (symbolic), DOFs in ``dofs`` order, road channels in
    ``road_channels`` order. ``values`` maps each symbol to its value in the model (SI units) and
    ``latex_names`` to its LaTeX; both are empty for numeric equations."""

    dofs: tuple[str, ...]
    road_channels: tuple[str, ...]
    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    Kr: np.ndarray
    Cr: np.ndarray
    values: dict = dataclasses.field(default_factory=dict)
    latex_names: dict = dataclasses.field(default_factory=dict)

    @property
    def is_symbolic(self) -> bool:
        return self.M.dtype == object

    def substitute(self, mapping: dict) -> Equations:
        """Symbolic equations with sympy's ``subs(mapping)`` on every entry, e.g. the paper's a, b,
        c, d for the mount positions, or :attr:`values` for numbers. ``latex_names`` is kept for the
        symbols that remain (new symbols print with sympy's default LaTeX)."""
        sub = np.vectorize(lambda e: e.subs(mapping), otypes=[object])
        return dataclasses.replace(self, **{f: sub(getattr(self, f)) for f in ("M", "C", "K", "Kr", "Cr")})


def symbolic_params(model: Model) -> tuple[dict, dict, dict]:
    """``(params, values, latex_names)``: the model's parameter pytree with sympy symbols in NumPy
    object arrays (the naming and zero rules of the module docstring; points and semi-active ranges
    keep their numbers, they do not enter the equations), each symbol's model value, and its LaTeX."""
    sp = _sympy()
    values, latex = {}, {}

    def symbol(base: str, owner: str, value: float, qualifier: str = "", keep_zero: bool = True):
        """``base_{owner,qualifier}``, or the number 0 for a zero value unless ``keep_zero``."""
        if not keep_zero and value == 0.0:
            return sp.Integer(0)
        tail = "," + qualifier if qualifier else ""
        s = sp.Symbol(f"{base}_{{{owner}{tail}}}")
        values[s] = float(value)
        latex[s] = f"{base}_{{{_latex_text(owner)}{tail}}}"
        return s

    topo, body, mount = model.topology, model.params["body"], model.params["mount"]
    mass, cg, inertia = [], [], []
    for i, b in enumerate(topo.body_names):
        mass.append(symbol("m", b, body["mass"][i]))
        cg.append([symbol(a, b, body["cg"][i, j], "G", keep_zero=False) for j, a in enumerate(AXES)])
        J = {}
        for r in range(3):
            for c in range(r, 3):
                J[r, c] = J[c, r] = symbol("I", b, body["inertia"][i, r, c], AXES[r] + AXES[c], keep_zero=r == c)
        inertia.append([[J[r, c] for c in range(3)] for r in range(3)])
    at, axes, stiffness, damping = [], [], [], []
    for i, m in enumerate(topo.mount_names):
        at.append([symbol(a, m, mount["at"][i, j]) for j, a in enumerate(AXES)])
        R = mount["axes"][i]
        identity = np.array_equal(R, np.eye(3))
        axes.append(
            np.eye(3, dtype=int)
            if identity
            else [[symbol("R", m, R[r, c], f"{r + 1}{c + 1}") for c in range(3)] for r in range(3)]
        )
        stiffness.append([symbol("k", m, mount["stiffness"][i, j], a, keep_zero=False) for j, a in enumerate(AXES)])
        damping.append([symbol("c", m, mount["damping"][i, j], a, keep_zero=False) for j, a in enumerate(AXES)])

    def array(rows, shape):
        return np.array(rows, dtype=object).reshape(shape)

    nb, nm = topo.n_bodies, len(topo.mount_names)
    params = {
        "body": {"mass": array(mass, (nb,)), "cg": array(cg, (nb, 3)), "inertia": array(inertia, (nb, 3, 3))},
        "mount": {
            "at": array(at, (nm, 3)),
            "axes": array(axes, (nm, 3, 3)),
            "stiffness": array(stiffness, (nm, 3)),
            "damping": array(damping, (nm, 3)),
        },
        "point": model.params["point"],
        "semi_active": model.params["semi_active"],
    }
    return params, values, latex


def _road_driven(model: Model) -> None:
    """ValueError for a model with a prescribed body: its equations are in relative coordinates
    with an inertial input (:mod:`vehjax.model`), which these forms do not write."""
    if model.topology.prescribed is not None:
        raise ValueError(
            f"{model.source}: body '{model.topology.prescribed}' is prescribed: its equations are M r'' + C r' + K r "
            "= -M T a_p in relative coordinates (vehjax.model), not written here; the road-driven model's are"
        )


def symbolic(model: Model) -> Equations:
    """The model's equations in symbols, from ``vehjax.assembly.matrices`` and
    ``road_input_matrices`` run on :func:`symbolic_params`. Raises ValueError for ``gravity = true``:
    the preload stiffness needs the static deflection (a pseudo-inverse of K), use :func:`numeric`."""
    from .assembly import matrices, road_input_matrices

    _road_driven(model)
    if model.topology.gravity:
        raise ValueError(
            f"{model.source}: symbolic equations are not available with gravity = true "
            "(the preload stiffness needs a pseudo-inverse of K); the numeric form includes it"
        )
    params, values, latex = symbolic_params(model)
    sympify = np.vectorize(_sympy().sympify, otypes=[object])  # the assembly's plain 0 -> sympy 0
    M, C, K = (sympify(A) for A in matrices(model.topology, params))
    Kr, Cr = (sympify(A) for A in road_input_matrices(model.topology, params))
    return Equations(model.dofs, model.topology.road_channels, M, C, K, Kr, Cr, values, latex)


def numeric(model: Model) -> Equations:
    """The model's equations with the coefficients of ``vehjax.assemble`` (float64, SI units)."""
    import jax

    from .assembly import as_jax, assemble, road_input_matrices

    _road_driven(model)
    M, C, K = assemble(model)
    with jax.enable_x64(True):
        Kr, Cr = (np.asarray(A) for A in road_input_matrices(model.topology, as_jax(model.params)))
    return Equations(model.dofs, model.topology.road_channels, M, C, K, Kr, Cr)


# ---------------------------------------------------------------------------------------------
# Rows


def coordinate_name(name: str, order: int = 0) -> str:
    """Text name of a coordinate: a DOF ``"cab.roll"`` -> ``"φ_cab"`` (order 1: ``"φ̇_cab"``, 2:
    ``"φ̈_cab"``), a road channel ``"FL"`` -> ``"u_FL"``. Also the name of its sympy symbol. Unicode
    NFC: a precomposed character where one exists (ẍ, ÿ), else a combining dot (z̈, φ̇)."""
    body, _, dof = name.rpartition(".")
    base, owner = (_COORDINATE[dof], body) if body else ("u", name)
    return unicodedata.normalize("NFC", f"{base}{_DOTS[order]}_{owner}")


def _latex_text(name: str) -> str:
    """A model name as upright LaTeX text (names hold letters, digits, '_' and '-')."""
    return r"\text{" + name.replace("_", r"\_") + "}"


def _coordinate_latex(name: str, order: int) -> str:
    body, _, dof = name.rpartition(".")
    base, owner = (_COORDINATE_LATEX[dof], body) if body else ("u", name)
    return _DOTS_LATEX[order].format(base) + "_{" + _latex_text(owner) + "}"


def select(all_dofs: tuple[str, ...], dofs=None) -> list[int]:
    """Indices in ``all_dofs`` of the named DOFs (all when ``dofs`` is empty or None), in the order
    given. Raises ValueError (one line) for a name that is not a DOF."""
    if not dofs:
        return list(range(len(all_dofs)))
    for d in dofs:
        if d not in all_dofs:
            bodies = dict.fromkeys(n.rpartition(".")[0] for n in all_dofs)
            raise ValueError(
                f"unknown DOF '{d}' (DOFs are <body>.<{'|'.join(DOF_SUFFIXES)}>, bodies: {', '.join(bodies)})"
            )
    return [all_dofs.index(d) for d in dofs]


def row_terms(eqs: Equations, i: int) -> tuple[list, list]:
    """``(lhs, rhs)`` of row i, each a list of ``(coefficient, coordinate, order)`` without zero
    coefficients (numeric: none within :data:`ROUND_OFF`): lhs the inertia, stiffness and damping
    terms per DOF, rhs the road terms."""

    def terms(blocks, names):
        out = []
        for A, order in blocks:
            if eqs.is_symbolic:
                keep = [c != 0 for c in A[i]]
            else:
                keep = np.abs(A[i]) > ROUND_OFF * np.abs(A).max(initial=0.0)
            out += [(A[i, j], names[j], order) for j in np.flatnonzero(keep)]
        return out

    lhs = terms(((eqs.M, 2), (eqs.K, 0), (eqs.C, 1)), eqs.dofs)
    rhs = terms(((eqs.Kr, 0), (eqs.Cr, 1)), eqs.road_channels)
    return lhs, rhs


def sympy_equations(eqs: Equations, dofs=None) -> list:
    """The rows as ``sympy.Eq(lhs, rhs)``, coordinates as symbols named by :func:`coordinate_name`."""
    sp = _sympy()

    def side(terms):
        return sp.Add(*(sp.sympify(c) * sp.Symbol(coordinate_name(n, o)) for c, n, o in terms))

    return [sp.Eq(*map(side, row_terms(eqs, i)), evaluate=False) for i in select(eqs.dofs, dofs)]


# ---------------------------------------------------------------------------------------------
# Printing


def _number_text(v: float) -> str:
    text = f"{v:.6g}"
    return "" if text == "1" else text


def _number_latex(v: float) -> str:
    mantissa, _, exponent = f"{v:.6g}".partition("e")
    text = mantissa + (rf" \cdot 10^{{{int(exponent)}}}" if exponent else "")
    return "" if text == "1" else text


def _expression_text(c) -> str:
    text = _sympy().sstr(c, order="lex")
    for k in range(2, 10):
        text = text.replace(f"**{k}", str(k).translate(_SUPERSCRIPT))
    text = text.replace("*", "·")
    return f"({text})" if c.is_Add else text


def _expression_latex(c, names: dict) -> str:
    text = _sympy().latex(c, symbol_names=names, order="lex")
    return rf"\left({text}\right)" if c.is_Add else text


def _signed(parts: list[tuple[bool, str]]) -> list[str]:
    """Terms with their signs, ``["a", "+ b", "- c"]``; ``["0"]`` for none."""
    if not parts:
        return ["0"]
    (negative, first), rest = parts[0], parts[1:]
    return [("-" if negative else "") + first] + [("- " if n else "+ ") + text for n, text in rest]


def _side(eqs: Equations, terms: list, latex: bool) -> list[str]:
    """The signed terms of one side of a row as text or LaTeX: a sum coefficient in parentheses,
    a unit coefficient left out, the sign of a product (or number) pulled out front."""
    parts = []
    for c, name, order in terms:
        if eqs.is_symbolic:
            negative = not c.is_Add and c.could_extract_minus_sign()
            c = -c if negative else c
            text = "" if c == 1 else (_expression_latex(c, eqs.latex_names) if latex else _expression_text(c))
        else:
            negative, text = c < 0, (_number_latex if latex else _number_text)(abs(c))
        coordinate = _coordinate_latex(name, order) if latex else coordinate_name(name, order)
        parts.append((negative, f"{text}{' ' if latex else '·'}{coordinate}" if text else coordinate))
    return _signed(parts)


def to_text(eqs: Equations, dofs=None) -> str:
    """One line per row: ``m_{cab}·ẍ_cab + (k_{cab_FL,x} + …)·x_cab + … = 0`` (numbers as %.6g)."""
    rows = []
    for i in select(eqs.dofs, dofs):
        lhs, rhs = (" ".join(_side(eqs, terms, latex=False)) for terms in row_terms(eqs, i))
        rows.append(f"{lhs} = {rhs}")
    return "\n".join(rows)


def to_latex(eqs: Equations, dofs=None) -> str:
    r"""An ``align*`` environment (amsmath) laid out like the paper's eq. 2: each row left-aligned
    and broken before a term that would take a line past :data:`LATEX_LINE` source characters
    (never before the ``=``), continuation lines indented with ``\qquad`` and rows 1ex apart (a row
    too wide for TeX's 5.75 m limit would not typeset)."""
    rows = []
    for i in select(eqs.dofs, dofs):
        lhs, rhs = (_side(eqs, terms, latex=True) for terms in row_terms(eqs, i))
        lines = [""]
        for token in lhs + ["= " + rhs[0]] + rhs[1:]:
            if lines[-1] and len(lines[-1]) + len(token) > LATEX_LINE and not token.startswith("="):
                lines.append(r"\qquad " + token)
            else:
                lines[-1] = f"{lines[-1]} {token}" if lines[-1] else token
        rows.append(" \\\\\n".join("&" + line for line in lines))
    return "\\begin{align*}\n" + " \\\\[1ex]\n".join(rows) + "\n\\end{align*}"
