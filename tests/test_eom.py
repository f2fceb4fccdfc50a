"""Equations of motion in symbols (vehjax.eom, `vehjax eom`): the symbolic matrices are the JAX
assembly's, cab6 gives the paper's eq. 2 as corrected, and the printed forms (text, LaTeX) say
exactly what the matrices say."""

import functools
import re
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
import sympy as sp
from conftest import body, model_from, mount, random_model
from matplotlib import mathtext
from test_paper import eq2_coefficients

import vehjax
from vehjax import eom
from vehjax.assembly import as_jax, matrices, road_input_matrices
from vehjax.cli import main
from vehjax.model import DOF_SUFFIXES

S = sp.Symbol
PAPER_NAMES = ("x", "y", "z", "phi", "theta", "psi")  # the paper's x, y, z, φ, θ, ψ
MATRICES = ("M", "C", "K", "Kr", "Cr")


def evaluate(A: np.ndarray, values: dict) -> np.ndarray:
    """Entries of an object array (sympy expressions or numbers) at ``values`` (symbol -> number)."""
    if A.dtype != object:
        return A
    rule = {s: sp.Float(v, 17) for s, v in values.items()}
    return np.array([float(sp.sympify(e).xreplace(rule)) for e in A.ravel()]).reshape(A.shape)


def jax_equations(model, params) -> list[np.ndarray]:
    """M, C, K, K_r, C_r from the JAX assembly for a parameter pytree of floats."""
    with jax.enable_x64(True):
        p = as_jax(params)
        return [np.asarray(A) for A in (*matrices(model.topology, p), *road_input_matrices(model.topology, p))]


@functools.cache
def load(name: str):
    """A preset, or "random": three bodies, body-body mounts, rotated mount axes, full inertia
    tensors, off-origin CGs and road inputs (every kind of symbol), or "small": the same kinds on
    two bodies and three mounts."""
    if name == "random":
        return model_from(random_model(np.random.default_rng(11), n_bodies=3, n_mounts=9, ground_mounts=4, road=True))
    if name == "small":
        return model_from(random_model(np.random.default_rng(12), n_bodies=2, n_mounts=3, ground_mounts=2, road=True))
    return vehjax.load_model(name)


@functools.cache
def symbolic(name: str) -> eom.Equations:
    return eom.symbolic(load(name))


@pytest.mark.parametrize("name", ["cab6", "cabframe12", "truck48", "random"])
def test_symbolic_matrices_equal_the_jax_assembly_at_random_values(name):
    model, eqs = load(name), symbolic(name)
    params, values, _ = eom.symbolic_params(model)
    assert set().union(*(sp.sympify(e).free_symbols for f in MATRICES for e in getattr(eqs, f).ravel())) <= set(values)
    # at the model's own values: the model's matrices
    for f, A in zip(MATRICES, jax_equations(model, model.params)):
        np.testing.assert_allclose(
            evaluate(getattr(eqs, f), eqs.values), A, rtol=1e-12, atol=1e-9 * np.abs(A).max(initial=1)
        )
    # at random values (any sign: the entries are polynomials): the assembly of those values
    rng = np.random.default_rng(5)
    rand = {s: rng.uniform(-2, 2) for s in values}
    numeric = jax.tree_util.tree_map(lambda leaf: evaluate(leaf, rand), params)
    for f, A in zip(MATRICES, jax_equations(model, numeric)):
        np.testing.assert_allclose(
            evaluate(getattr(eqs, f), rand), A, rtol=1e-11, atol=1e-11 * np.abs(A).max(initial=1)
        )


def test_zero_and_identity_parameters_stay_numbers():
    cab = symbolic("cab6")
    names = {str(s) for s in cab.values}
    assert "m_{cab}" in names and "I_{cab,yy}" in names and "z_{cab_FL}" in names and "c_{cab_RR,z}" in names
    assert not any(
        n.startswith(("R_", "I_{cab,xy")) or n.endswith(",G}") for n in names
    )  # identity axes, no products, CG at 0
    truck = symbolic("truck48")
    names = {str(s) for s in truck.values}
    assert "x_{frame,G}" in names and "y_{frame,G}" not in names  # the truck's CGs lie on y = 0
    assert "k_{tyre_FL,z}" in names and "k_{tyre_FL,x}" not in names  # free-rolling tyre: kx = 0
    rotated = symbolic("random")
    assert "R_{m0,23}" in {str(s) for s in rotated.values} and "I_{b0,xy}" in {str(s) for s in rotated.values}


# --- cab6 = eq. 2 ---------------------------------------------------------------------------

a, b, c, d = sp.symbols("a b c d")
CAB6_MOUNTS = {"cab_FL": (1, a, c), "cab_FR": (2, a, -d), "cab_RL": (3, -b, c), "cab_RR": (4, -b, -d)}

# Eq. 2-a…2-f corrected (docs/paper-notes.md), written from the paper's printed form. Each row is
# the stiffness part in k_i and q; the damping part is the same form in c_i and q̇ (as the paper
# writes it), so "{k}" below stands for k or c and "{q}" for the coordinate or its rate.
EQ2_CORRECTED = [
    "({k}_1x + {k}_2x + {k}_3x + {k}_4x)*x{q} + (-c*{k}_1x + d*{k}_2x - c*{k}_3x + d*{k}_4x)*psi{q}",
    "({k}_1y + {k}_2y + {k}_3y + {k}_4y)*y{q} + (a*{k}_1y + a*{k}_2y - b*{k}_3y - b*{k}_4y)*psi{q}",
    "({k}_1z + {k}_2z + {k}_3z + {k}_4z)*z{q} + (-a*{k}_1z - a*{k}_2z + b*{k}_3z + b*{k}_4z)*theta{q}"
    " + (c*{k}_1z - d*{k}_2z + c*{k}_3z - d*{k}_4z)*phi{q}",
    "(c*{k}_1z + c*{k}_3z - d*{k}_2z - d*{k}_4z)*z{q} + (-a*c*{k}_1z + a*d*{k}_2z + b*c*{k}_3z - b*d*{k}_4z)*theta{q}"
    " + (c**2*{k}_1z + d**2*{k}_2z + c**2*{k}_3z + d**2*{k}_4z)*phi{q}",
    "(-a*{k}_1z - a*{k}_2z + b*{k}_3z + b*{k}_4z)*z{q}"
    " + (a**2*{k}_1z + a**2*{k}_2z + b**2*{k}_3z + b**2*{k}_4z)*theta{q}"
    " + (-a*c*{k}_1z + a*d*{k}_2z + b*c*{k}_3z - b*d*{k}_4z)*phi{q}",
    "(a*{k}_1y + a*{k}_2y - b*{k}_3y - b*{k}_4y)*y{q} + (-c*{k}_1x + d*{k}_2x - c*{k}_3x + d*{k}_4x)*x{q}"
    " + (a**2*({k}_1y + {k}_2y) + b**2*({k}_3y + {k}_4y) + c**2*({k}_1x + {k}_3x) + d**2*({k}_2x + {k}_4x))*psi{q}",
]
INERTIA = ["m*xdd", "m*ydd", "m*zdd", "I_xx*phidd", "I_yy*thetadd", "I_zz*psidd"]

# Eq. 2 as printed (seed text), reading the purely typographic k_1lz as k_1z and 2-f's damping yaw
# term (printed "…)ψ") as ψ̇: what remains are the paper's substantive errors.
EQ2_PRINTED = [
    "m*xdd + (k_1x + k_2x + k_3x + k_4x)*x + c*(-k_1x - k_3x + k_2x + k_4x)*psi + (c_1x + c_2x + c_3x + c_4x)*xd"
    " + c*(-c_1x - c_3x + c_2x + c_4x)*psid",
    "m*ydd - y*(k_1y + k_2y + k_3y + k_4y) - psi*c*(k_1y + k_2y - k_3y - k_4y) + yd*(c_1y + c_2y + c_3y + c_4y)"
    " + psid*c*(c_1y + c_2y - c_3y - c_4y)",
    "m*zdd + (k_1z + k_2z + k_3z + k_4z)*z + (-a*k_1z - a*k_2z + b*k_3z + b*k_4z)*theta"
    " + c*(k_1z + k_2z - k_3z - k_4z)*phi"
    " + (c_1z + c_2z + c_3z + c_4z)*zd + (-a*c_1z - a*c_2z + b*c_3z + b*c_4z)*thetad"
    " + c*(c_1z + c_3z - c_2z - c_4z)*phid",
    "I_xx*phidd + (c*k_1z + c*k_3z - d*k_2z - d*k_4z)*z + c*(-a*k_1z + a*k_2z + b*k_3z - b*k_4z)*theta"
    " + c**2*(k_1z + k_2z + k_3z + k_4z)*phi + c*(c_1z + c*c_3z - c_2z - c_4z)*zd"
    " + c*(-a*c_1z + a*c_2z + b*c_3z - b*c_4z)*thetad"
    " + c**2*(c_1z + c_2z + c_3z + c_4z)*phid",
    "I_yy*thetadd + (-a*k_1z - a*k_2z + b*k_3z + b*k_4z)*z + (a**2*k_1z + a**2*k_2z + b**2*k_3z + b**2*k_4z)*theta"
    " + c*(-a*k_1z + a*k_2z + b*k_3z - b*k_4z)*phi + (-a*c_1z - a*c_2z + b*c_3z + b*c_4z)*zd"
    " + (a**2*c_1z + a**2*c_2z + b**2*c_3z + b**2*c_4z)*thetad + c*(-a*c_1z + a*c_2z + b*c_3z - b*c_4z)*phid",
    "I_zz*psidd + (a*k_1y + a*k_2y - b*k_3y - b*k_4y)*y + (a*c_1y + a*c_2y - b*c_3y - b*c_4y)*yd"
    " + (a**2*k_1y + a**2*k_2y + b**2*k_3y + b**2*k_4y + c**2*k_1x + c**2*k_2x + c**2*k_3x + c**2*k_4x)*psi"
    " + (a**2*c_1y + a**2*c_2y + b**2*c_3y + b**2*c_4y + c**2*c_1x + c**2*c_2x + c**2*c_3x + c**2*c_4x)*psid"
    " + c*(-k_1x - k_3x + k_2x + k_4x)*x + c*(-c_1x - c_3x + c_2x + c_4x)*xd",
]


def coordinates():
    """The paper's coordinate names (x, xd, xdd, …, psidd) -> the symbols of vehjax's cab6 rows."""
    return {
        p + dots: S(eom.coordinate_name(f"cab.{dof}", order))
        for dof, p in zip(DOF_SUFFIXES, PAPER_NAMES)
        for order, dots in enumerate(("", "d", "dd"))
    }


def paper(text: str):
    return sp.parse_expr(text, local_dict=coordinates())


def eq2_corrected():
    return [
        paper(f"{i} + " + row.format(k="k", q="") + " + " + row.format(k="c", q="d"))
        for i, row in zip(INERTIA, EQ2_CORRECTED)
    ]


def cab6_in_paper_symbols():
    """``cab6``'s symbolic equations in the paper's names (docs/eom.md): mount i = FL, FR, RL, RR at
    (a, c, 0), (a, −d, 0), (−b, c, 0), (−b, −d, 0) with k_ix, c_ix; m; I_xx, I_yy, I_zz."""
    subs = {S("m_{cab}"): S("m"), **{S(f"I_{{cab,{ax}{ax}}}"): S(f"I_{ax}{ax}") for ax in "xyz"}}
    for name, (i, x, y) in CAB6_MOUNTS.items():
        subs.update({S(f"x_{{{name}}}"): x, S(f"y_{{{name}}}"): y, S(f"z_{{{name}}}"): 0})
        subs.update({S(f"{kc}_{{{name},{ax}}}"): S(f"{kc}_{i}{ax}") for kc in "kc" for ax in "xyz"})
    eqs = symbolic("cab6")
    assert set(eqs.values) <= set(subs)
    return eqs.substitute(subs)


def coefficients(rows, order: int) -> sp.Matrix:
    """6×6 coefficient matrix of the rows in the coordinates (order 0), rates (1) or accelerations (2)."""
    q = [coordinates()[p + ("", "d", "dd")[order]] for p in PAPER_NAMES]
    return sp.Matrix([[sp.expand(r).coeff(v) for v in q] for r in rows])


def test_cab6_symbolic_equations_are_eq2_corrected():
    rows = eom.sympy_equations(cab6_in_paper_symbols())
    for row, oracle in zip(rows, eq2_corrected(), strict=True):
        assert row.rhs == 0
        assert sp.expand(row.lhs - oracle) == 0


def test_the_restated_eq2_is_the_hand_derived_oracle_of_test_paper():
    rng = np.random.default_rng(2)
    K = coefficients(eq2_corrected(), 0)
    for _ in range(3):
        geo = dict(zip((a, b, c, d), rng.uniform(0.3, 1.5, 4)))
        k = rng.uniform(1e3, 1e5, (4, 3))
        values = {**geo, **{S(f"k_{i + 1}{ax}"): k[i, j] for i in range(4) for j, ax in enumerate("xyz")}}
        np.testing.assert_allclose(np.array(K.subs(values), float), eq2_coefficients(*geo.values(), k), rtol=1e-12)


def test_docs_show_the_generated_rows():
    """docs/eom.md prints cab6's rows in the paper's symbols and one general row: the program's output."""
    doc = (Path(__file__).parent.parent / "docs" / "eom.md").read_text(encoding="utf-8")
    for row in eom.to_text(cab6_in_paper_symbols()).splitlines():
        assert f"vehjax: {row}\n" in doc
    assert eom.to_text(symbolic("cab6"), ["cab.x"]) + "\n" in doc


def differing_entries(rows, printed, order, subs=None):
    A, B = (
        coefficients([r.subs(subs or {}) for r in rows], order),
        coefficients([p.subs(subs or {}) for p in printed], order),
    )
    sym = ("x", "y", "z", "φ", "θ", "ψ")
    return {(sym[i], sym[j]) for i in range(6) for j in range(6) if sp.expand(A[i, j] - B[i, j]) != 0}


def test_eq2_as_printed_differs_where_docs_say():
    """docs/eom.md: with c = d the printed eq. 2 is wrong in K (y,y), (y,ψ), (z,φ) and C (y,ψ), (φ,z);
    with c ≠ d also wherever c stands for d."""
    rows = [r.lhs for r in eom.sympy_equations(cab6_in_paper_symbols())]
    printed = [paper(p) for p in EQ2_PRINTED]
    assert differing_entries(rows, printed, 2) == set()
    assert differing_entries(rows, printed, 0, {d: c}) == {("y", "y"), ("y", "ψ"), ("z", "φ")}
    assert differing_entries(rows, printed, 1, {d: c}) == {("y", "ψ"), ("φ", "z")}
    c_for_d = {("x", "ψ"), ("ψ", "x"), ("φ", "φ"), ("φ", "θ"), ("θ", "φ"), ("ψ", "ψ")}
    assert differing_entries(rows, printed, 0) == {("y", "y"), ("y", "ψ"), ("z", "φ")} | c_for_d
    assert differing_entries(rows, printed, 1) == {("y", "ψ"), ("φ", "z"), ("z", "φ")} | c_for_d
    # 2-f read literally (the damping sum on ψ, not ψ̇) moves it from C (ψ,ψ) into K (ψ,ψ)
    literal = printed[:5] + [paper(EQ2_PRINTED[5].replace("c_4x)*psid", "c_4x)*psi"))]
    assert ("ψ", "ψ") in differing_entries(rows, literal, 0, {d: c}) & differing_entries(rows, literal, 1, {d: c})


# --- printing ---------------------------------------------------------------------------------

_MATHTEXT = mathtext.MathTextParser("path")


def latex_rows(tex: str) -> list[str]:
    """The equations of an align* environment, each joined into one line: an equation is lines
    "&…" ending in "\\\\" ("\\\\[1ex]" after its last line, none after the last equation),
    continuation lines start with "&\\qquad", and it has one "="."""
    lines = tex.splitlines()
    assert lines[0] == r"\begin{align*}" and lines[-1] == r"\end{align*}"
    rows, current = [], []
    for k, line in enumerate(lines[1:-1], 1):
        assert line.startswith("&") and line.startswith(r"&\qquad ") == bool(current)
        body, end = re.fullmatch(r"&(?:\\qquad )?(.*?)( \\\\(?:\[1ex\])?)?", line).groups()
        current.append(body)
        if end != r" \\":
            assert (end is None) == (k == len(lines) - 2)
            rows.append(" ".join(current))
            assert rows[-1].count("=") == 1
            current = []
    return rows


def render(row: str) -> None:
    """Typeset one row with matplotlib's TeX-math parser: raises ValueError on broken LaTeX."""
    _MATHTEXT.parse("$" + row + "$")


@pytest.mark.parametrize(
    "name, in_symbols, dofs",
    [
        ("cab6", True, None),
        ("cab6", False, None),
        ("cabframe12", True, ["cab.x", "frame.pitch"]),
        ("truck48", False, None),
        ("truck48", True, ["wheel_RR.z"]),
        ("small", True, ["b0.z"]),
    ],
)
def test_latex_output_typesets(name, in_symbols, dofs):
    model = load(name)
    eqs = symbolic(name) if in_symbols else eom.numeric(model)
    rows = latex_rows(eom.to_latex(eqs, dofs))
    assert len(rows) == len(dofs or model.dofs)
    for row in rows:
        render(row)


def test_the_latex_check_rejects_broken_latex():
    row = latex_rows(eom.to_latex(symbolic("cab6"), ["cab.z"]))[0]
    render(row)
    for broken in (row.replace(r"\right)", ")", 1), row.replace("}", "", 1), row.replace(r"\ddot", r"\ddott")):
        with pytest.raises(ValueError):
            render(broken)


def parse_numeric_rows(text: str, eqs) -> list[np.ndarray]:
    """Rebuild M, C, K, K_r, C_r from printed numeric rows ("1300·ẍ_cab - 19800·θ_cab + … = …")."""
    names = {eom.coordinate_name(n, o): (n, o) for n in eqs.dofs + eqs.road_channels for o in range(3)}
    out = {f: np.zeros_like(getattr(eqs, f)) for f in MATRICES}
    for i, line in enumerate(text.splitlines()):
        for side, expr in zip(("lhs", "rhs"), line.split(" = ")):
            for sign, coef, coord in re.findall(r"(^-|^| [-+] )(?:([0-9.e+-]+)·)?(\S+)", expr):
                if coord == "0":
                    continue
                n, order = names[coord]
                value = float(coef or 1) * (-1 if sign.strip() == "-" else 1)
                field = {("lhs", 2): "M", ("lhs", 1): "C", ("lhs", 0): "K", ("rhs", 0): "Kr", ("rhs", 1): "Cr"}[
                    side, order
                ]
                j = (eqs.dofs if side == "lhs" else eqs.road_channels).index(n)
                out[field][i, j] = value
    return [out[f] for f in MATRICES]


@pytest.mark.parametrize("name", ["cab6", "truck48"])
def test_numeric_text_rows_are_the_assembled_matrices(name):
    eqs = eom.numeric(load(name))
    for f, A in zip(MATRICES, parse_numeric_rows(eom.to_text(eqs), eqs)):
        B = getattr(eqs, f)
        B = np.where(np.abs(B) > eom.ROUND_OFF * np.abs(B).max(initial=0), B, 0)  # round-off is not printed
        np.testing.assert_allclose(A, B, rtol=5e-6, atol=0)


def test_symbolic_text_rows_parse_back_to_the_equations():
    eqs = symbolic("cab6")
    text = eom.to_text(eqs)
    # symbol and coordinate names -> identifiers, then the text is Python: "·" "²" -> "*" "**2"
    names = sorted(
        [str(s) for s in eqs.values] + [eom.coordinate_name(n, o) for n in eqs.dofs for o in range(3)],
        key=len,
        reverse=True,
    )
    table = {}
    for j, n in enumerate(names):
        text = text.replace(n, f"_s{j}_")
        table[f"_s{j}_"] = S(n)
    text = text.replace("·", "*").replace("²", "**2")
    for line, row in zip(text.splitlines(), eom.sympy_equations(eqs), strict=True):
        lhs, rhs = (sp.parse_expr(side, local_dict=table) for side in line.split(" = "))
        assert sp.expand(lhs - row.lhs) == 0 and rhs == row.rhs == 0


def test_road_inputs_on_the_right_hand_side():
    eqs = symbolic("truck48")
    assert eom.to_text(eqs, ["wheel_FL.z"]).endswith(" = k_{tyre_FL,z}·u_FL + c_{tyre_FL,z}·u̇_FL")
    assert eom.to_text(eqs, ["cab.z"]).endswith(" = 0")
    numeric = eom.to_text(eom.numeric(vehjax.load_model("truck48")), ["wheel_FL.z"])
    assert numeric.endswith(" = 900000·u_FL + 1000·u̇_FL")


# --- CLI ----------------------------------------------------------------------------------------


def test_cli_numeric_rows_and_dof_selection(capsys):
    assert main(["eom", "cab6"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 6 and lines[0].startswith("1300·ẍ_cab + 200000·x_cab") and lines[0].endswith(" = 0")
    assert main(["eom", "cab6", "--dof", "cab.pitch", "--dof", "cab.z"]) == 0
    pitch, z = capsys.readouterr().out.splitlines()
    assert pitch.startswith("1100·θ̈_cab") and z.startswith("1300·z̈_cab")


def test_cli_symbolic_and_latex(capsys):
    assert main(["eom", "cab6", "--symbolic", "--dof", "cab.x"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("m_{cab}·ẍ_cab + (k_{cab_FL,x} + k_{cab_FR,x} + k_{cab_RL,x} + k_{cab_RR,x})·x_cab")
    assert main(["eom", "cabframe12", "--symbolic", "--latex"]) == 0
    rows = latex_rows(capsys.readouterr().out.strip())
    assert len(rows) == 12
    render(rows[0])


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["eom", "cab6", "--dof", "cab.q"],
            "unknown DOF 'cab.q' (DOFs are <body>.<x|y|z|roll|pitch|yaw>, bodies: cab)",
        ),
        (["eom", "nope"], "no such model file or preset"),
    ],
)
def test_cli_errors_are_one_line(capsys, argv, message):
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and message in captured.err and captured.err.count("\n") == 1


def gravity_doc():
    at = [(1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0)]
    return {
        "gravity": True,
        "body": [body("b", 100, (0, 0, 0.5), np.diag([10, 12, 14]))],
        "mount": [mount(f"m{i}", "b", "ground", p, (1e4, 1e4, 1e4)) for i, p in enumerate(at)],
    }


def test_gravity_models_are_numeric_only(tmp_path, capsys):
    model = model_from(gravity_doc(), tmp_path)
    with pytest.raises(ValueError, match="not available with gravity = true"):
        eom.symbolic(model)
    np.testing.assert_array_equal(eom.numeric(model).K, vehjax.assemble(model)[2])  # preload stiffness included
    assert main(["eom", model.source, "--symbolic"]) == 2
    assert "not available with gravity = true" in capsys.readouterr().err
    assert main(["eom", model.source]) == 0


def test_without_sympy_numeric_works_and_symbolic_says_what_to_install(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "sympy", None)  # import sympy now raises ImportError
    assert main(["eom", "cab6", "--dof", "cab.x"]) == 0
    assert capsys.readouterr().out.startswith("1300·ẍ_cab")
    assert main(["eom", "cab6", "--symbolic"]) == 2
    err = capsys.readouterr().err
    assert err == "vehjax eom: error: symbolic equations need sympy: pip install 'vehjax[symbolic]'\n"
