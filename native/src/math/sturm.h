// Real roots of a monic degree-10 polynomial, as the P3.5P solver needs them:
// isolation by Sturm sequences (several points per round, one per vector
// lane), then Laguerre steps on several brackets side by side, finished by one
// Newton step. Moderate accuracy suffices: the solver polishes inaccurate
// roots on its own equations afterwards.
//
// Header-only on purpose: the solver's solve function is flattened and
// compiled once per CPU kind (see native/CMakeLists.txt), and only code
// inlined into it gets the AVX2/FMA version. Internal to the native core.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>

#include "math/lanes.h"
#include "math/polynomial.h"

namespace p35p {
namespace math {

// Relative Laguerre step below which a root is taken as converged.
constexpr double kRootStep = 1e-6;
// After a Laguerre step below this (relative), one Newton step finishes.
constexpr double kNewtonSwitch = 1e-3;
// A remainder's leading coefficient below this times the largest coefficient
// of the dividend is zero up to rounding: the degree drops by more than one.
constexpr double kNegligibleLead = 1e-14;
// Intervals narrower than this (relative to max(1, |x|)) are not split
// further: a cluster of roots, a multiple root, or a bracket squeezed by
// bisection to rounding.
constexpr double kMinRelativeWidth = 1e-12;

// s_1 of the Sturm chains: p' / 10 of the monic degree-10 p, monic itself.
inline void monic_derivative(const double c[11], double d[10]) {
  for (int i = 0; i < 10; ++i) d[i] = (i + 1) * c[i + 1] * 0.1;
}

// Sturm sequence s_0 = p, s_1 = p', s_{k+1} = -(s_{k-1} mod s_k), each
// scaled to a unit leading coefficient. Stored as the quotients of
// s_{k-1} = Q_k s_k - n_k s_{k+1}, so that evaluating the whole sequence
// costs a few flops per member.
class SturmChain {
 public:
  // c: coefficients ascending, c[10] = 1.
  explicit SturmChain(const double c[11]) {
    double prev[11], cur[11];
    for (int i = 0; i <= 10; ++i) prev[i] = c[i];
    monic_derivative(c, cur);
    int dp = 10, dc = 9;
    length_ = 2;
    while (true) {
      // prev = Q cur + rem.
      double rem[11];
      for (int i = 0; i <= dp; ++i) rem[i] = prev[i];
      double* q = quotient_[length_ - 1];
      qdeg_[length_ - 1] = dp - dc;
      for (int d = dp; d >= dc; --d) {
        const double f = rem[d] * cur[dc];  // cur[dc] = +-1
        q[d - dc] = f;
        for (int i = 0; i <= dc; ++i) rem[d - dc + i] -= f * cur[i];
      }
      int dr = dc - 1;
      double scale = 0.0;
      for (int i = 0; i <= dp; ++i) scale = std::max(scale, std::abs(prev[i]));
      // Leading coefficients that are zero up to rounding are dropped.
      while (dr >= 0 && std::abs(rem[dr]) <= kNegligibleLead * scale) --dr;
      if (dr < 0) break;  // cur is the gcd: a multiple root; the chain ends at cur
      const double lead = std::abs(rem[dr]);
      scale_[length_ - 1] = lead;
      for (int i = 0; i <= dc; ++i) prev[i] = cur[i];
      const double inv = -1.0 / lead;
      for (int i = 0; i <= dr; ++i) cur[i] = rem[i] * inv;
      dp = dc;
      dc = dr;
      ++length_;
      if (dc == 0) break;
    }
    // The last two members, evaluated directly.
    for (int i = 0; i <= dp; ++i) last_[0][i] = prev[i];
    for (int i = 0; i <= dc; ++i) last_[1][i] = cur[i];
    last_deg_[0] = dp;
    last_deg_[1] = dc;
    all_linear_ = true;
    for (int k = 1; k <= length_ - 2; ++k) all_linear_ = all_linear_ && qdeg_[k] == 1;
  }

  // Number of sign changes of the sequence at x. An exact zero counts as
  // positive, which only matters on a measure-zero set of points.
  // *p0 = s_0(x) = p(x).
  int sign_changes(double x, double* p0) const {
    double next = horner(last_[1], last_deg_[1], x);   // s_m
    double value = horner(last_[0], last_deg_[0], x);  // s_{m-1}
    int changes = std::signbit(next) != std::signbit(value);
    for (int k = length_ - 2; k >= 1; --k) {
      const double q =
          all_linear_ ? quotient_[k][0] + quotient_[k][1] * x : horner(quotient_[k], qdeg_[k], x);
      const double prev = q * value - scale_[k] * next;
      changes += std::signbit(prev) != std::signbit(value);
      next = value;
      value = prev;
    }
    *p0 = value;
    return changes;
  }

  // The same at kLanes points (the interface of GenericSturmChain).
  void sign_changes(Lanes x, LaneMask* changes, Lanes* p0) const {
    for (int l = 0; l < kLanes; ++l) {
      double value;
      (*changes)[l] = sign_changes(x[l], &value);
      (*p0)[l] = value;
    }
  }

 private:
  double quotient_[11][11];
  int qdeg_[11];
  double scale_[11];
  double last_[2][11];
  int last_deg_[2];
  int length_;
  bool all_linear_;  // the generic case: every degree drops by one
};

// The Sturm chain of the generic case, where every remainder's degree drops by
// exactly one: s_{k-1} = (a_k + b_k x) s_k - n_k s_{k+1} (k = 1..9), s_9
// linear, s_10 constant, members scaled to leading coefficients +-1 (s_0 = p,
// s_1 = p' / 10). Fixed sizes throughout: construction and evaluation unroll.
// build() returns false (use SturmChain) when a leading coefficient vanishes
// up to rounding, i.e. the degree drops by more (a multiple root, say).
class GenericSturmChain {
 public:
  bool build(const double c[11]) {
    double cur[10];
    monic_derivative(c, cur);
    bool lead_negative[11] = {false, false};
    return step<1>(c, cur, lead_negative);
  }

  // Sign changes of the sequence at kLanes points x; p0 = p(x).
  void sign_changes(Lanes x, LaneMask* changes, Lanes* p0) const {
    Lanes next = Lanes{} + s10_;
    Lanes value = s9_[0] + s9_[1] * x;
    LaneMask count = sign_differs(next, value);
    for (int k = 9; k >= 1; --k) {
      const Lanes prev = (a_[k] + b_[k] * x) * value - n_[k] * next;
      count += sign_differs(prev, value);
      next = value;
      value = prev;
    }
    *changes = count;
    *p0 = value;
  }

  // Sign changes at -inf and +inf (from the leading coefficients).
  int changes_at_minus_inf() const { return v_minus_inf_; }
  int changes_at_plus_inf() const { return v_plus_inf_; }

 private:
  // prev = s_{K-1} (degree 11 - K), cur = s_K (degree 10 - K).
  template <int K>
  bool step(const double* prev, const double* cur, bool* lead_negative) {
    constexpr int dp = 11 - K, dc = 10 - K;
    if constexpr (K == 10) {
      s9_[0] = prev[0];
      s9_[1] = prev[1];
      s10_ = cur[0];
      v_plus_inf_ = v_minus_inf_ = 0;
      for (int k = 0; k < 10; ++k) {
        // s_k has degree 10 - k: at -inf its sign flips for odd degrees.
        v_plus_inf_ += lead_negative[k] != lead_negative[k + 1];
        v_minus_inf_ += (lead_negative[k] != ((10 - k) % 2 == 1)) !=
                        (lead_negative[k + 1] != ((9 - k) % 2 == 1));
      }
      return true;
    } else {
      // prev = (q0 + q1 x) cur + rem, cur[dc] = +-1.
      const double q1 = prev[dp] * cur[dc];
      const double q0 = (prev[dp - 1] - q1 * cur[dc - 1]) * cur[dc];
      double rem[dc];
      rem[0] = prev[0] - q0 * cur[0];
      for (int i = 1; i < dc; ++i) rem[i] = prev[i] - q1 * cur[i - 1] - q0 * cur[i];
      double scale = 0.0;
      for (int i = 0; i <= dp; ++i) scale = std::max(scale, std::abs(prev[i]));
      const double lead = std::abs(rem[dc - 1]);
      // Same test as SturmChain: a leading coefficient zero up to rounding.
      if (!(lead > kNegligibleLead * scale)) return false;
      a_[K] = q0;
      b_[K] = q1;
      n_[K] = lead;
      double next[dc];
      const double inv = -1.0 / lead;
      for (int i = 0; i < dc; ++i) next[i] = rem[i] * inv;
      lead_negative[K + 1] = next[dc - 1] < 0.0;
      return step<K + 1>(cur, next, lead_negative);
    }
  }

  double a_[10], b_[10], n_[10];
  double s9_[2], s10_;
  int v_minus_inf_, v_plus_inf_;
};

// p (degree 10), p' and p''/2 split into even and odd parts: q(x) = E(x^2) +
// x O(x^2). Evaluating the halves in x^2 halves the length of the dependent
// multiply-add chains of Horner's scheme (the root refinement is latency
// bound).
struct SplitPolynomial {
  double pe[6], po[5];  // p
  double de[5], dd[5];  // p'
  double se[5], so[4];  // p'' / 2
  explicit SplitPolynomial(const double c[11]) {
    for (int j = 0; j < 6; ++j) pe[j] = c[2 * j];
    for (int j = 0; j < 5; ++j) {
      po[j] = c[2 * j + 1];
      de[j] = (2 * j + 1) * c[2 * j + 1];
      dd[j] = (2 * j + 2) * c[2 * j + 2];
      se[j] = 0.5 * (2 * j + 2) * (2 * j + 1) * c[2 * j + 2];
    }
    for (int j = 0; j < 4; ++j) so[j] = 0.5 * (2 * j + 3) * (2 * j + 2) * c[2 * j + 3];
  }
  template <class T>
  void evaluate(T x, T* f, T* df) const {
    const T y = x * x;
    *f = horner_fixed<5>(pe, y) + x * horner_fixed<4>(po, y);
    *df = horner_fixed<4>(de, y) + x * horner_fixed<4>(dd, y);
  }
  template <class T>
  void evaluate(T x, T* f, T* df, T* d2f) const {
    const T y = x * x;
    *f = horner_fixed<5>(pe, y) + x * horner_fixed<4>(po, y);
    *df = horner_fixed<4>(de, y) + x * horner_fixed<4>(dd, y);
    *d2f = horner_fixed<4>(se, y) + x * horner_fixed<3>(so, y);
  }
};

// An interval (a, b) holding exactly one root of p, with p(a) and p(b) of
// opposite signs; fa = p(a).
struct Bracket {
  double a, b, fa;
};

// The roots of p in up to kLanes brackets, refined side by side: Laguerre
// steps (cubic convergence, and unlike Newton fast from far away), bisection
// where one would leave the bracket. Each step is one long dependent chain;
// the lanes make independent chains that the CPU runs in parallel (vector
// instructions, branch-free). Moderate accuracy suffices: inaccurate roots
// are polished afterwards.
inline void refine_roots(const SplitPolynomial& poly, const Bracket* brackets, int n,
                         double* roots) {
  constexpr double kDegree = 10.0;
  Lanes a, b, fa;
  for (int l = 0; l < kLanes; ++l) {
    const Bracket& br = brackets[l < n ? l : 0];  // spare lanes repeat a real one
    a[l] = br.a;
    b[l] = br.b;
    fa[l] = br.fa;
  }
  Lanes x = 0.5 * (a + b);
  Lanes step = Lanes{}, scale = Lanes{} + 1.0;  // the last step, relative to scale
  // A lane is done once its step falls below kNewtonSwitch (relative): then
  // its error is about step^3 and one Newton step (cheaper than a Laguerre
  // one: no p'', no square root) squares it. Done lanes are frozen until all
  // are done.
  LaneMask done = LaneMask{};
  for (int iter = 0; iter < 40 && !all(done); ++iter) {
    Lanes f, df, d2f;  // d2f = p''/2
    poly.evaluate(x, &f, &df, &d2f);
    const LaneMask same_side = ~((f > 0.0) ^ (fa > 0.0));
    const Lanes lo = select(same_side, x, a), hi = select(same_side, b, x);
    // Laguerre: x - n / (G +- sqrt((n-1)(nH - G^2))), G = p'/p, H = G^2 - p''/p,
    // multiplied through by p: one division on the dependent chain, not three.
    // (Overflow of the products for huge x gives a NaN step: bisection.)
    const Lanes H = df * df - 2.0 * f * d2f;  // p^2 H
    const Lanes disc = (kDegree - 1.0) * (kDegree * H - df * df);
    const Lanes root = sqrt(select(disc > 0.0, disc, Lanes{}));
    Lanes next = x - kDegree * f / (df + copysign(root, df));
    // Out of the bracket (aiming at another root): bisection.
    next = select((next > lo) & (next < hi), next, 0.5 * (lo + hi));
    const Lanes next_abs = abs(next);
    const Lanes next_scale = select(next_abs > 1.0, next_abs, Lanes{} + 1.0);
    const Lanes next_step = abs(next - x);
    const LaneMask keep = done | (f == 0.0);
    a = select(keep, a, lo);
    b = select(keep, b, hi);
    step = select(keep, step, next_step);
    scale = select(keep, scale, next_scale);
    x = select(keep, x, next);
    done = keep | (next_step <= kNewtonSwitch * next_scale) |
           (hi - lo <= kMinRelativeWidth * next_scale);
  }
  // The finishing Newton step, except where converged to rounding already
  // or squeezed by bisection.
  Lanes g, dg;
  poly.evaluate(x, &g, &dg);
  const Lanes newton = x - g / dg;
  const LaneMask finish = (step > kRootStep * scale) & (b - a > kMinRelativeWidth * scale) &
                          (newton > a) & (newton < b);
  x = select(finish, newton, x);
  for (int l = 0; l < n; ++l) roots[l] = x[l];
}

// Real roots of p isolated by Sturm sequences on (lo, hi), which holds all of
// them, given the sign changes and values of p at lo and hi (only the signs
// matter): brackets of single roots, and midpoints of intervals too tight to
// split (a cluster or a multiple root), at most 10 in all. Each round
// evaluates the chain at kLanes points at once, spread over the intervals
// still holding several roots (or none yet bracketed by a sign change).
template <class Chain>
void isolate_roots(const Chain& chain, double lo, double hi, int v_lo, int v_hi, double p_lo,
                   double p_hi, Bracket brackets[10], int* num_brackets, double clusters[10],
                   int* num_clusters) {
  struct Interval {
    double a, b;
    double pa, pb;  // p(a), p(b)
    int va, vb;  // sign changes of the chain at a, b
  };
  // Disjoint intervals, each holding a root: at most 10 (the capacity checks
  // only guard against sign counts spoilt by rounding).
  Interval pending[10], split[10];
  int num_pending = 0;
  *num_brackets = *num_clusters = 0;
  if (v_lo > v_hi) pending[num_pending++] = {lo, hi, p_lo, p_hi, v_lo, v_hi};
  for (int round = 0; round < 64 && num_pending > 0; ++round) {
    int num_split = 0, num_carried = 0;
    for (int k = 0; k < num_pending; ++k) {
      const Interval& iv = pending[k];
      const double mid = 0.5 * (iv.a + iv.b);
      if (iv.va - iv.vb == 1 && iv.pa != 0.0 && iv.pb != 0.0 && (iv.pa > 0.0) != (iv.pb > 0.0)) {
        brackets[(*num_brackets)++] = {iv.a, iv.b, iv.pa};
      } else if (iv.b - iv.a <= kMinRelativeWidth * std::max(1.0, std::abs(mid))) {
        clusters[(*num_clusters)++] = mid;
      } else if (num_split < kLanes) {
        split[num_split++] = iv;
      } else {
        pending[num_carried++] = iv;  // next round (k >= num_carried: no overlap)
      }
    }
    if (num_split == 0) break;
    // Interval k gets points[k] evenly spaced points, kLanes in all.
    int points[kLanes];
    Lanes x, p;
    LaneMask v;
    for (int k = 0; k < num_split; ++k) points[k] = kLanes / num_split + (k < kLanes % num_split);
    for (int k = 0, l = 0; k < num_split; ++k) {
      const double width = (split[k].b - split[k].a) / (points[k] + 1);
      for (int j = 1; j <= points[k]; ++j) x[l++] = split[k].a + j * width;
    }
    chain.sign_changes(x, &v, &p);
    // The pieces holding roots become the pending intervals of the next round.
    num_pending = num_carried;
    const int capacity = 10 - *num_brackets - *num_clusters;
    for (int k = 0, first = 0; k < num_split; first += points[k++]) {
      double a = split[k].a, pa = split[k].pa;
      int va = split[k].va;
      for (int j = 0; j <= points[k]; ++j) {
        const int l = first + j;  // the piece's right end: point l, or split[k].b for the last
        const bool last = j == points[k];
        const double b = last ? split[k].b : x[l], pb = last ? split[k].pb : p[l];
        const int vb = last ? split[k].vb : static_cast<int>(v[l]);
        if (va > vb && num_pending < capacity) pending[num_pending++] = {a, b, pa, pb, va, vb};
        a = b;
        pa = pb;
        va = vb;
      }
    }
  }
}

// |v| < 2^exponent_bound(v) for finite v (v = 0: a very negative number).
inline int exponent_bound(double v) {
  std::uint64_t bits;
  std::memcpy(&bits, &v, sizeof bits);
  return static_cast<int>((bits >> 52) & 0x7ff) - 1022;
}

// Distinct real roots of the monic degree-10 polynomial c (ascending
// coefficients, c[10] = 1), in no particular order; returns their number.
// Roots of a tight cluster or a multiple root come as one (the midpoint of
// their interval).
inline int real_roots_degree10(const double c[11], double roots[10]) {
  // Fujiwara's bound |root| < 2 max_k |c_{10-k}|^(1/k) (|c_0 / 2| for k = 10),
  // rounded up to a power of 2 through the exponents of the coefficients.
  int e = -30;
  for (int k = 1; k <= 10; ++k) {
    const int ek = exponent_bound(c[10 - k]) - (k == 10 ? 1 : 0);
    const int ceil_div = ek >= 0 ? (ek + k - 1) / k : -((-ek) / k);
    e = std::max(e, ceil_div);
  }
  if (e > 1000) return 0;
  // Kioustelidis' bounds, usually tighter on each side: positive roots are
  // below 2 max |c_k|^(1/(10-k)) over the negative c_k; negative roots likewise
  // with p(-x), i.e. c_k (-1)^k.
  int e_pos = -30, e_neg = -30;
  for (int k = 0; k < 10; ++k) {
    const int d = 10 - k;
    const int ek = exponent_bound(c[k]);
    const int ceil_div = ek >= 0 ? (ek + d - 1) / d : -((-ek) / d);
    const bool negative = c[k] < 0.0;
    if (negative) e_pos = std::max(e_pos, ceil_div);
    if (negative != (k % 2 == 1)) e_neg = std::max(e_neg, ceil_div);
  }
  const double hi = std::ldexp(1.0, std::min(e, e_pos) + 1);
  const double lo = -std::ldexp(1.0, std::min(e, e_neg) + 1);
  Bracket brackets[10];
  double clusters[10];
  int num_brackets, num_clusters;
  GenericSturmChain generic;
  if (generic.build(c)) {
    // No root outside (lo, hi): the counts there are those at -+infinity,
    // and the monic even-degree p is positive there.
    isolate_roots(generic, lo, hi, generic.changes_at_minus_inf(), generic.changes_at_plus_inf(),
                  1.0, 1.0, brackets, &num_brackets, clusters, &num_clusters);
  } else {
    const SturmChain chain(c);
    double p_lo, p_hi;
    const int v_lo = chain.sign_changes(lo, &p_lo);
    const int v_hi = chain.sign_changes(hi, &p_hi);
    isolate_roots(chain, lo, hi, v_lo, v_hi, p_lo, p_hi, brackets, &num_brackets, clusters,
                  &num_clusters);
  }
  const SplitPolynomial poly(c);
  for (int k = 0; k < num_brackets; k += kLanes) {
    refine_roots(poly, brackets + k, std::min(kLanes, num_brackets - k), roots + k);
  }
  for (int k = 0; k < num_clusters; ++k) roots[num_brackets + k] = clusters[k];
  return num_brackets + num_clusters;
}

}  // namespace math
}  // namespace p35p
