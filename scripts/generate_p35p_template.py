#!/usr/bin/env python3
"""Derive the P3.5P polynomial system (Wu, CVPR 2015) with sympy and write the
C++ that builds its elimination template:
native/src/solvers/p35p_template.generated.h.

Derivation (paper Sec. 4):
  * camera P = [K_theta R_rho | T], K_theta = [[fc,-fs,0],[fs,fc,0],[0,0,1]],
    R_rho from the homogeneous quaternion [1, qx, qy, 0] (Eq. 11);
  * T is eliminated through the depth of one point; the four quadruple
    constraints {(x1,y1),x2,y3}, {(x1,y1),x3,y2}, {(x2,y2),x4,y3},
    {(x3,y3),x4,y2} (Eq. 17) are linear in (fc, fs, 1): F(qx,qy) [fc,fs,1]^T = 0;
  * the four 3x3 minors of F are sextics in (qx, qy); multiplied by
    {qx^2, qx*qy, qx, qy, 1} they give the paper's 20x30 template. Their top
    forms are all proportional to (qx^2 + qy^2)^3, so one minor and three
    quintic combinations give a smaller, equivalent 17x27 template;
  * on an exact (rational) instance the script checks these facts and which
    monomials the template needs, picks its columns, then emits the code;
  * the Groebner basis quartics turn the action-matrix eigenproblem into a
    4x4 polynomial pencil in qx whose determinant (degree 10) is emitted too.

Usage: generate_p35p_template.py [--output PATH] [--check]
"""

from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

import sympy as sp
from sympy.polys.matrices import DomainMatrix

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUTPUT = REPO / "native" / "src" / "solvers" / "p35p_template.generated.h"

qx, qy = sp.symbols("qx qy")
fc, fs = sp.symbols("fc fs")

# Quadruple constraints {(x_i, y_i), x_j, y_k} as (i, j, k), 0-based (paper Sec. 4.1).
QUADS = [(0, 1, 2), (0, 2, 1), (1, 3, 2), (2, 3, 1)]
# Multipliers of the quintics in the template (those of the minors in Sec. 4.3).
MULTIPLIERS = [(2, 0), (1, 1), (1, 0), (0, 1), (0, 0)]

# Data symbols, printed as the C++ array accesses of the generated functions.
XS = [sp.Symbol(f"x[{i}]") for i in range(4)]
YS = [sp.Symbol(f"y[{i}]") for i in range(4)]
WS = [[sp.Symbol(f"X[{i}][{c}]") for c in range(3)] for i in range(4)]

# Structured parameters of one row of F (13 numbers):
#   columns 0, 1 (fc, fs): p0 + p1 qx + p2 qy + p3 (qx^2 - qy^2) + p4 qx qy
#   column 2 (constant):    p0 qx + p1 qy + p2 (1 - qx^2 - qy^2)
BASIS_FCFS = [sp.Integer(1), qx, qy, qx**2 - qy**2, qx * qy]
BASIS_CONST = [qx, qy, 1 - qx**2 - qy**2]
ROW_PARAMS = 13


def mono_index(a: int, b: int) -> int:
    """Index of qx^a qy^b in a graded coefficient array: degree d = a + b
    occupies [d(d+1)/2, (d+1)(d+2)/2), ordered by decreasing power of qx."""
    d = a + b
    return d * (d + 1) // 2 + b


def monomials(max_degree: int) -> list[tuple[int, int]]:
    return [(d - b, b) for d in range(max_degree + 1) for b in range(d + 1)]


def grevlex_key(m: tuple[int, int]) -> tuple[int, int]:
    """Sort key, larger = greater in GRevLex with qx > qy."""
    return (m[0] + m[1], m[0])


def rotation_rho() -> sp.Matrix:
    return sp.Matrix(
        [
            [1 + qx**2 - qy**2, 2 * qx * qy, 2 * qy],
            [2 * qx * qy, 1 - qx**2 + qy**2, -2 * qx],
            [-2 * qy, 2 * qx, 1 - qx**2 - qy**2],
        ]
    )


def quadruple_constraint(rot: sp.Matrix, i: int, j: int, k: int) -> sp.Expr:
    """Eq. 17 for a camera [[fc,-fs,0],[fs,fc,0],[0,0,1]] * rot."""
    r1, r2, r3 = rot.row(0), rot.row(1), rot.row(2)
    dj = sp.Matrix([WS[j][c] - WS[i][c] for c in range(3)])
    dk = sp.Matrix([WS[k][c] - WS[i][c] for c in range(3)])
    row_x = fc * r1 - fs * r2 - XS[j] * r3
    row_y = fs * r1 + fc * r2 - YS[k] * r3
    return sp.expand((YS[i] - YS[k]) * (row_x * dj)[0] - (XS[i] - XS[j]) * (row_y * dk)[0])


def derive_f_params() -> list[list[sp.Expr]]:
    """The 13 structured parameters of each row of F, as expressions in the data."""
    rot = rotation_rho()
    rows = []
    for i, j, k in QUADS:
        g = sp.Poly(quadruple_constraint(rot, i, j, k), fc, fs)
        entries = [g.coeff_monomial(fc), g.coeff_monomial(fs), g.coeff_monomial(1)]
        params: list[sp.Expr] = []
        for col, entry in enumerate(entries):
            p = sp.Poly(entry, qx, qy)
            c = {m: p.coeff_monomial(qx ** m[0] * qy ** m[1]) for m in monomials(2)}
            if col < 2:
                vals = [c[(0, 0)], c[(1, 0)], c[(0, 1)], c[(2, 0)], c[(1, 1)]]
                basis = BASIS_FCFS
            else:
                vals = [c[(1, 0)], c[(0, 1)], c[(0, 0)]]
                basis = BASIS_CONST
            rebuilt = sum(v * b for v, b in zip(vals, basis))
            assert sp.expand(rebuilt - entry) == 0, "unexpected structure of F"
            params.extend(vals)
        # The linear parts of the fc and fs columns are related (R1, R2 are
        # the first two rows of the same rotation): exploited by minor2.
        assert sp.expand(params[6] - params[2]) == 0 and sp.expand(params[7] + params[1]) == 0
        rows.append(params)
    return rows


def derive_degeneracy_rows() -> list[list[sp.Expr]]:
    """Rows of D: the quadruple constraints for P = [[a,b,0,.],[b,-a,0,.],[0,0,1,.]]
    (Eq. 19) are linear in (a, b, 1). Written with fc = 1, fs = 0 and rot the
    rotation part of that P."""
    a, b = sp.symbols("a b")
    rot = sp.Matrix([[a, b, 0], [b, -a, 0], [0, 0, 1]])
    rows = []
    for i, j, k in QUADS:
        g = sp.Poly(quadruple_constraint(rot, i, j, k).subs({fc: 1, fs: 0}), a, b)
        rows.append([g.coeff_monomial(a), g.coeff_monomial(b), g.coeff_monomial(1)])
    return rows


def row_entries(params) -> list[sp.Expr]:
    """The three entries of a row of F from its 13 structured parameters."""
    e0 = sum(params[n] * BASIS_FCFS[n] for n in range(5))
    e1 = sum(params[5 + n] * BASIS_FCFS[n] for n in range(5))
    e2 = sum(params[10 + n] * BASIS_CONST[n] for n in range(3))
    return [e0, e1, e2]


def coeff_array(expr: sp.Expr, degree: int) -> list[sp.Expr]:
    p = sp.Poly(sp.expand(expr), qx, qy)
    out = [sp.Integer(0)] * len(monomials(degree))
    for (ea, eb), c in p.terms():
        out[mono_index(ea, eb)] = c
    return out


def derive_minor2():
    """2x2 minor of columns (fc, fs) of rows a, b: a quartic (15 coefficients)."""

    def row_symbols(name):
        r = [sp.Symbol(f"{name}[{n}]") for n in range(ROW_PARAMS)]
        r[6], r[7] = r[2], -r[1]  # see derive_f_params
        return r

    a, b = row_symbols("a"), row_symbols("b")
    ea, eb = row_entries(a), row_entries(b)
    return coeff_array(ea[0] * eb[1] - ea[1] * eb[0], 4)


def derive_minor3():
    """3x3 minor of rows (r0, r1, r2) of F, expanded along the constant column:
    c0 * M(r1,r2) - c1 * M(r0,r2) + c2 * M(r0,r1), with c_i the constant-column
    parameters (3 each) and M the 2x2 minors (15 coefficients each)."""
    cs = [[sp.Symbol(f"c{i}[{n}]") for n in range(3)] for i in range(3)]
    ms = [[sp.Symbol(f"m{i}[{n}]") for n in range(15)] for i in range(3)]
    quartic = [monomials(4)[n] for n in range(15)]
    total = 0
    for i, sign in enumerate((1, -1, 1)):
        const_entry = sum(cs[i][n] * BASIS_CONST[n] for n in range(3))
        m2 = sum(ms[i][n] * qx ** e[0] * qy ** e[1] for n, e in enumerate(quartic))
        total += sign * const_entry * m2
    return coeff_array(total, 6)


PENCIL_DEGREES = [4, 3, 2, 1]  # degree in qx of column b of the pencil below


def derive_pencil_determinant():
    """det of the 4x4 pencil M(qx): entry (r, b) is a polynomial in qx of degree
    below PENCIL_DEGREES[b] (coefficient symbols M[r][b][e]), plus qx^deg on the
    diagonal (the leading monomial of quartic r lies in column r). Expanded
    along columns 3, 2, then 1, then 0: returns (2x2 minors, 3x3 minors,
    determinant) as coefficient expressions in the previous stage's symbols."""
    lam = sp.Symbol("lam")

    def entry(r, b):
        deg = PENCIL_DEGREES[b]
        lead = lam**deg if r == b else 0
        return lead + sum(sp.Symbol(f"M[{r}][{b}][{e}]") * lam**e for e in range(deg))

    def coeffs(expr, degree):
        p = sp.Poly(sp.expand(expr), lam)
        return [p.coeff_monomial(lam**e) for e in range(degree + 1)]

    pairs = [(a, b) for a in range(4) for b in range(a + 1, 4)]
    m2 = {pr: coeffs(entry(pr[0], 2) * entry(pr[1], 3) - entry(pr[0], 3) * entry(pr[1], 2), 3) for pr in pairs}
    m2_sym = {pr: sum(sp.Symbol(f"m2[{n}][{e}]") * lam**e for e in range(4)) for n, pr in enumerate(pairs)}
    triples = [tuple(r for r in range(4) if r != d) for d in range(4)]
    m3 = {}
    for tr in triples:
        expr = 0
        for i, sign in enumerate((1, -1, 1)):
            rest = tuple(r for r in tr if r != tr[i])
            expr += sign * entry(tr[i], 1) * m2_sym[rest]
        m3[tr] = coeffs(expr, 6)
    det = 0
    for d in range(len(triples)):
        m3_sym = sum(sp.Symbol(f"m3[{d}][{e}]") * lam**e for e in range(7))
        det += (-1) ** d * entry(d, 0) * m3_sym
    return pairs, m2, triples, m3, coeffs(det, 10)


# --- the template structure, found on an exact instance --------------------------

# Generic small integers for the exact instance: image points then world points.
EXACT_IMAGE = [(3, -7), (-11, 5), (8, 13), (-4, -9)]
EXACT_WORLD = [(2, -5, 7), (-6, 3, 1), (9, 4, -8), (-1, -7, 5)]


def exact_minors(f_params) -> list[list[sp.Rational]]:
    subs = {}
    for i in range(4):
        subs[XS[i]] = sp.Integer(EXACT_IMAGE[i][0])
        subs[YS[i]] = sp.Integer(EXACT_IMAGE[i][1])
        for c in range(3):
            subs[WS[i][c]] = sp.Integer(EXACT_WORLD[i][c])
    rows = [[sp.expand(p.subs(subs)) for p in r] for r in f_params]
    entries = [row_entries(r) for r in rows]
    out = []
    for drop in range(4):
        keep = [r for r in range(4) if r != drop]
        m = sp.Matrix([[entries[r][c] for c in range(3)] for r in keep]).det()
        out.append(coeff_array(m, 6))
    return out


def rank_qq(rows) -> int:
    if not rows or not rows[0]:
        return 0
    return DomainMatrix.from_list_sympy(len(rows), len(rows[0]), rows).convert_to(sp.QQ).rank()


TOP = mono_index(6, 0)  # coefficient c_k of the minors' top form c_k (qx^2 + qy^2)^3
NUM_QUINTIC = len(monomials(5))
BASE_MULTIPLIERS = [(1, 0), (0, 0)]
QUARTICS = [(4, 0), (3, 1), (2, 2), (1, 3), (0, 4)]


def reduced_generators(minors, base):
    """The base minor and N_k = M_k - (c_k / c_base) M_base (k != base), whose
    top forms cancel: degree <= 5."""
    circle3 = sp.Poly(sp.expand((qx**2 + qy**2) ** 3), qx, qy)
    for m in minors:
        for ea, eb in monomials(6)[TOP:]:
            assert m[mono_index(ea, eb)] == m[TOP] * circle3.coeff_monomial(qx**ea * qy**eb)
    out = []
    for k in range(4):
        if k == base:
            continue
        n = [minors[k][i] - minors[k][TOP] / minors[base][TOP] * minors[base][i] for i in range(28)]
        assert all(v == 0 for v in n[NUM_QUINTIC:])
        out.append(n[:NUM_QUINTIC])
    return minors[base], out


def template_rows(minors, base):
    """Rows over monomials(7): M_base * BASE_MULTIPLIERS, then N_j * MULTIPLIERS."""
    all_monos = monomials(7)
    base_minor, quintics = reduced_generators(minors, base)
    rows = []

    def add(poly, monos, mult):
        row = [sp.Integer(0)] * len(all_monos)
        for n, (ea, eb) in enumerate(monos):
            row[mono_index(ea + mult[0], eb + mult[1])] = poly[n]
        rows.append(row)

    for mult in BASE_MULTIPLIERS:
        add(base_minor, monomials(6), mult)
    for q in quintics:
        for mult in MULTIPLIERS:
            add(q, monomials(5), mult)
    return rows


def template_structure(minors):
    """Columns of the elimination template.

    The minors' top forms are all proportional to (qx^2 + qy^2)^3, so
    subtracting multiples of one (the base) leaves three quintics N_j. The
    template is M_base * {qx, 1} and N_j * {qx^2, qx qy, qx, qy, 1}: 17 rows,
    whose row space holds the 5 quartics of the Groebner basis (the paper's
    20-row template of the 4 minors works too, but is larger)."""
    all_monos = monomials(7)
    rows = template_rows(minors, 0)
    used = sorted({all_monos[c] for r in rows for c, v in enumerate(r) if v != 0}, key=grevlex_key, reverse=True)
    high = [m for m in used if sum(m) >= 5]
    quartics = QUARTICS
    basis = sorted([m for m in used if sum(m) <= 3], key=grevlex_key, reverse=True)
    assert len(basis) == 10

    def rank(rows, monos):
        return rank_qq([[r[mono_index(*m)] for m in monos] for r in rows])

    # Columns of degree >= 5 are eliminated: take a basis of their column
    # space (greedy, GRevLex-descending); the left null space of these also
    # annihilates the other columns of degree >= 5, which are dropped.
    chosen: list[tuple[int, int]] = []
    for m in high:
        if rank(rows, chosen + [m]) == len(chosen) + 1:
            chosen.append(m)
    assert len(chosen) == len(rows) - len(quartics)
    # For any choice of base: the dropped columns are dependent, and the block
    # [chosen | quartics] is invertible, so the quartic rows of its G-J form
    # are the Groebner basis elements with leading terms qx^4 ... qy^4 and the
    # standard monomials are all monomials of degree <= 3.
    for base in range(4):
        rows_b = template_rows(minors, base)
        assert rank(rows_b, used) == len(rows_b)
        assert rank(rows_b, high) == rank(rows_b, chosen) == len(chosen)
        assert rank(rows_b, chosen + quartics) == len(rows_b)
    return chosen + quartics + basis, basis, quartics, len(rows)


# --- C++ emission -----------------------------------------------------------------


def cpp(expr: sp.Expr) -> str:
    return sp.ccode(expr, standard="c99")


def emit_assignments(lhs: list[str], exprs: list[sp.Expr], indent: str, prefix: str) -> list[str]:
    repl, reduced = sp.cse(exprs, symbols=sp.numbered_symbols(prefix), order="canonical")
    lines = [f"{indent}const double {s} = {cpp(e)};" for s, e in repl]
    lines += [f"{indent}{target} = {cpp(e)};" for target, e in zip(lhs, reduced)]
    return lines


def mono_str(m: tuple[int, int]) -> str:
    parts = []
    for name, e in (("qx", m[0]), ("qy", m[1])):
        if e == 1:
            parts.append(name)
        elif e > 1:
            parts.append(f"{name}^{e}")
    return "*".join(parts) or "1"


def generate() -> str:
    f_params = derive_f_params()
    d_rows = derive_degeneracy_rows()
    minor2 = derive_minor2()
    minor3 = derive_minor3()
    columns, basis, quartics, n_rows = template_structure(exact_minors(f_params))
    col_of = {m: c for c, m in enumerate(columns)}

    out: list[str] = []
    w = out.append
    w("// generated by scripts/generate_p35p_template.py, do not edit.")
    w("//")
    w("// Elimination template of the P3.5P solver (Wu, CVPR 2015, Sec. 4): the")
    w("// quadruple constraints F(qx,qy) [fc, fs, 1]^T = 0, the four 3x3 minors of F")
    w("// (sextics in qx, qy), the elimination template they fill and the degree-10")
    w("// polynomial of its action matrix.")
    w("//")
    w("// Polynomial coefficient arrays are graded: qx^a qy^b sits at index")
    w("// d(d+1)/2 + b with d = a + b (1, qx, qy, qx^2, qx*qy, qy^2, ...).")
    w("#pragma once")
    w("")
    w("#include <cstring>")
    w("")
    w("#include <Eigen/Core>")
    w("")
    w("namespace p35p {")
    w("namespace generated {")
    w("")
    w("// Quadruple constraints {(x_i, y_i), x_j, y_k} as {i, j, k} (0-based).")
    w("constexpr int kQuads[4][3] = {" + ", ".join("{%d, %d, %d}" % q for q in QUADS) + "};")
    w("")
    w(f"constexpr int kRowParams = {ROW_PARAMS};")
    w("")
    w("// Structured parameters p[0..12] of each row of F:")
    w("//   F(r,0) = p0 + p1 qx + p2 qy + p3 (qx^2 - qy^2) + p4 qx qy")
    w("//   F(r,1) = p5 + p6 qx + p7 qy + p8 (qx^2 - qy^2) + p9 qx qy")
    w("//   F(r,2) = p10 qx + p11 qy + p12 (1 - qx^2 - qy^2)")
    w("// Uses x[0..3], y[0..2] (y[3] is the filtering coordinate) and X[0..3].")
    w("inline void compute_f_params(const double x[4], const double y[4], const double X[4][3],")
    w("                             double p[4][kRowParams]) {")
    lhs = [f"p[{r}][{n}]" for r in range(4) for n in range(ROW_PARAMS)]
    out.extend(emit_assignments(lhs, [e for r in f_params for e in r], "  ", "t"))
    w("}")
    w("")
    w("// D (Sec. 4.4): the quadruple constraints of cameras [[a,b,0,.],[b,-a,0,.],[0,0,1,.]]")
    w("// (rotation quaternion [0, *, *, 0]) read D [a, b, 1]^T = 0.")
    w("inline void compute_degeneracy_matrix(const double x[4], const double y[4],")
    w("                                      const double X[4][3], double D[4][3]) {")
    lhs = [f"D[{r}][{c}]" for r in range(4) for c in range(3)]
    out.extend(emit_assignments(lhs, [e for r in d_rows for e in r], "  ", "t"))
    w("}")
    w("")
    w("// 2x2 minor F(a,0) F(b,1) - F(a,1) F(b,0) of rows with parameters a, b (quartic).")
    w("inline void minor2(const double* a, const double* b, double m[15]) {")
    out.extend(emit_assignments([f"m[{n}]" for n in range(15)], minor2, "  ", "t"))
    w("}")
    w("")
    w("// 3x3 minor of rows (r0, r1, r2) by expansion along the constant column:")
    w("// c_i = constant-column parameters of r_i, m0 = minor2(r1, r2),")
    w("// m1 = minor2(r0, r2), m2 = minor2(r0, r1). Result: a sextic (28 coefficients).")
    w("inline void minor3(const double* c0, const double* c1, const double* c2,")
    w("                   const double* m0, const double* m1, const double* m2, double out[28]) {")
    out.extend(emit_assignments([f"out[{n}]" for n in range(28)], minor3, "  ", "t"))
    w("}")
    w("")
    w("// The four 3x3 minors of F; minor k omits row k.")
    w("inline void compute_minors(const double p[4][kRowParams], double minors[4][28]) {")
    pairs = [(a, b) for a in range(4) for b in range(a + 1, 4)]
    w("  double m2[6][15];  // pairs " + ", ".join(f"({a},{b})" for a, b in pairs))
    for n, (a, b) in enumerate(pairs):
        w(f"  minor2(p[{a}], p[{b}], m2[{n}]);")
    pair_index = {pr: n for n, pr in enumerate(pairs)}
    for drop in range(4):
        r = [k for k in range(4) if k != drop]
        m = [pair_index[(r[1], r[2])], pair_index[(r[0], r[2])], pair_index[(r[0], r[1])]]
        w(
            f"  minor3(p[{r[0]}] + 10, p[{r[1]}] + 10, p[{r[2]}] + 10, "
            f"m2[{m[0]}], m2[{m[1]}], m2[{m[2]}], minors[{drop}]);"
        )
    w("}")
    w("")
    n_elim = len(columns) - len(quartics) - len(basis)
    w(f"constexpr int kTemplateRows = {n_rows};")
    w(f"constexpr int kTemplateCols = {len(columns)};")
    w(f"constexpr int kEliminated = {n_elim};  // columns of degree >= 5")
    w("// Template columns (GRevLex-descending within each group): the eliminated")
    w("// monomials of degree >= 5, the 5 quartics, the 10 standard monomials.")
    w("// The other monomials of degree <= 7 lie in the span of the eliminated")
    w("// columns and are dropped.")
    w(f"constexpr int kTemplateColumns[{len(columns)}][2] = {{")
    for n in range(0, len(columns), 6):
        w("    " + " ".join("{%d, %d}," % m for m in columns[n : n + 6]))
    w("};")
    w("// Standard monomials = the last 10 template columns, the action-matrix basis.")
    w("constexpr int kBasis[10][2] = {" + ", ".join("{%d, %d}" % m for m in basis) + "};")
    w("")
    w("// The minors' top forms are c_k (qx^2 + qy^2)^3, c_k = minors[k][kTopIndex].")
    w(f"constexpr int kTopIndex = {TOP};")
    w(f"constexpr int kSexticSize = {len(monomials(6))};   // coefficients of a minor")
    w(f"constexpr int kQuinticSize = {NUM_QUINTIC};  // coefficients of degree <= 5")
    w("// quintics[j] = minor k - (c_k / c_base) minor base for the k != base in")
    w("// increasing order: their degree-6 parts cancel, leaving degree <= 5.")
    w("inline void reduce_minors(const double minors[4][kSexticSize], int base,")
    w("                          double quintics[3][kQuinticSize]) {")
    w("  const double* mb = minors[base];")
    w("  for (int k = 0, j = 0; k < 4; ++k) {")
    w("    if (k == base) continue;")
    w("    const double r = minors[k][kTopIndex] / mb[kTopIndex];")
    w("    for (int i = 0; i < kQuinticSize; ++i) quintics[j][i] = minors[k][i] - r * mb[i];")
    w("    ++j;")
    w("  }")
    w("}")
    w("")
    w("// Rows: the base minor times {" + ", ".join(mono_str(m) for m in BASE_MULTIPLIERS) + "}, then quintic j times")
    w("// {" + ", ".join(mono_str(m) for m in MULTIPLIERS) + "} (row 2 + 5j + s); entries in dropped columns are")
    w("// left out.")
    w("// Rows padded to an even length (the padding stays zero) for vectorised row")
    w("// operations.")
    w("constexpr int kTemplateStride = kTemplateCols + kTemplateCols % 2;")
    w("using TemplateMatrix = Eigen::Matrix<double, kTemplateRows, kTemplateStride, Eigen::RowMajor>;")
    w("inline void fill_template(const double base[kSexticSize],")
    w("                          const double quintics[3][kQuinticSize],")
    w("                          TemplateMatrix& T) {")
    w("  // Whole-vector zero stores, fully unrolled (T.setZero() compiles to a scalar")
    w("  // loop, memset to rep stos with its start-up cost).")
    w('  static_assert(kTemplateRows * kTemplateStride % 4 == 0, "whole vectors");')
    w("  typedef double Zero4 __attribute__((vector_size(32), aligned(8), may_alias));")
    w("  Zero4* zero = reinterpret_cast<Zero4*>(T.data());")
    w("#pragma GCC unroll 128")
    w("  for (int i = 0; i < kTemplateRows * kTemplateStride / 4; ++i) zero[i] = Zero4{};")
    for s_idx, (ma, mb) in enumerate(BASE_MULTIPLIERS):
        for n, (ea, eb) in enumerate(monomials(6)):
            c = col_of.get((ea + ma, eb + mb))
            if c is not None:
                w(f"  T({s_idx}, {c}) = base[{n}];")
    w("  for (int j = 0; j < 3; ++j) {")
    w("    const double* q = quintics[j];")
    for s_idx, (ma, mb) in enumerate(MULTIPLIERS):
        parts = []
        for n, (ea, eb) in enumerate(monomials(5)):
            c = col_of.get((ea + ma, eb + mb))
            if c is not None:
                parts.append((c, n))
        for c, n in sorted(parts):
            w(f"    T({len(BASE_MULTIPLIERS)} + 5 * j + {s_idx}, {c}) = q[{n}];")
    w("  }")
    w("}")
    w("")
    # The quartics g_r = Q5[r] + sum_j red[r][j] b_j (r < 4, leading terms
    # qx^4, qx^3 qy, qx^2 qy^2, qx qy^3) are linear in u = (1, qy, qy^2, qy^3)
    # with coefficients polynomial in qx: M(qx) u = 0. This is the eigenproblem
    # of the action matrix of qx on kBasis with its trivial rows eliminated, so
    # det M(qx) (monic, degree 10) is that matrix's characteristic polynomial.
    w("// Pencil M(qx) (u = [1, qy, qy^2, qy^3]^T, M(qx) u = 0) from the reduced")
    w("// quartics: row r is Q5[r] + sum_j red[r][j] kBasis[j], Q5 = qx^4, qx^3 qy,")
    w("// qx^2 qy^2, qx qy^3 (red = the first 4 quartic rows of the template's G-J")
    w("// form on the basis columns). Entry (r, b) is a polynomial in qx, ascending.")
    w("constexpr int kPencilDegree[4] = {" + ", ".join(str(d) for d in PENCIL_DEGREES) + "};")
    w("inline void fill_pencil(const double red[4][10], double M[4][4][5]) {")
    w("  for (int r = 0; r < 4; ++r)")
    w("    for (int b = 0; b < 4; ++b)")
    w("      for (int e = 0; e < 5; ++e) M[r][b][e] = 0.0;")
    for r in range(4):
        for j, (a, b) in enumerate(basis):
            assert a < PENCIL_DEGREES[b]
            w(f"  M[{r}][{b}][{a}] = red[{r}][{j}];  // {mono_str((a, b))}")
        qa, qb = quartics[r]
        assert qb == r and qa == PENCIL_DEGREES[qb]
        w(f"  M[{r}][{qb}][{qa}] = 1.0;  // {mono_str((qa, qb))}")
    w("}")
    w("")
    pairs2, m2, triples, m3, det = derive_pencil_determinant()
    w("// det M(qx): coefficients c[0..10] ascending; c[10] = 1.")
    w("inline void pencil_determinant(const double M[4][4][5], double c[11]) {")
    w("  double m2[6][4];  // 2x2 minors of columns 2, 3; rows " + ", ".join(f"({a},{b})" for a, b in pairs2))
    lhs = [f"m2[{n}][{e}]" for n in range(6) for e in range(4)]
    out.extend(emit_assignments(lhs, [e for pr in pairs2 for e in m2[pr]], "  ", "t"))
    w("  double m3[4][7];  // 3x3 minors of columns 1..3; minor d omits row d")
    lhs = [f"m3[{d}][{e}]" for d in range(4) for e in range(7)]
    out.extend(emit_assignments(lhs, [e for tr in triples for e in m3[tr]], "  ", "s"))
    lhs = [f"c[{e}]" for e in range(11)]
    out.extend(emit_assignments(lhs, det, "  ", "r"))
    w("}")
    w("")
    w("}  // namespace generated")
    w("}  // namespace p35p")
    return "\n".join(out) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT)
    parser.add_argument(
        "--check", action="store_true", help="exit non-zero if the output file differs from what would be written"
    )
    args = parser.parse_args()
    text = generate()
    if args.check:
        current = args.output.read_text() if args.output.exists() else ""
        if current != text:
            sys.stdout.writelines(
                difflib.unified_diff(
                    current.splitlines(True), text.splitlines(True), str(args.output), "generated", n=1
                )
            )
            print(f"{args.output} is out of date; rerun {Path(__file__).name}", file=sys.stderr)
            return 1
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
