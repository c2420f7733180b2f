// P3.5P minimal solver (Wu, CVPR 2015), following the outline of Table 2.
//
// The four sextic minors fill the generated elimination template (an
// equivalent, smaller form of the paper's 20x30 one); its reduction yields
// the Groebner basis quartics. The eigenproblem of their action matrix
// (multiplication by qx) is solved as the equivalent monic degree-10
// polynomial det M(qx) (generated): its real roots (math/sturm.h), qy from the
// null vector of M(qx), (fc, fs) from F(qx, qy) by least squares, then the
// camera. Roots not accurate enough are polished by Newton on the quadruple
// constraints before the camera is accepted (with the filter on, only if they
// can pass it). The per-root recovery, like the root finding, runs on several
// roots at once (math/lanes.h: vector lanes, branch-free).
//
// The arithmetic of a solve is one flattened function (solve_working_frame),
// compiled for AVX2/FMA and for baseline x86-64, chosen at load time where
// the compiler supports it (see native/CMakeLists.txt).
#include "p35p/p35p.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#include <Eigen/Geometry>

#include "math/lanes.h"
#include "math/polynomial.h"
#include "math/sturm.h"
#include "solvers/p35p_template.generated.h"

namespace p35p {

const char* to_string(P35PStatus status) {
  switch (status) {
    case P35PStatus::kOk: return "ok";
    case P35PStatus::kNonFinite: return "non-finite input";
    case P35PStatus::kDegenerate: return "degenerate configuration";
    case P35PStatus::kTemplateFailed: return "elimination template rank-deficient";
    case P35PStatus::kFocalUnobservable: return "focal length unobservable (plane seen head-on)";
  }
  return "unknown";
}

namespace {

// A P3.5P instance in the solver's working frame: x-half convention,
// normalised image and world coordinates, possibly rotated world.
struct Problem {
  double x[4], y[4];
  double X[4][3];
};

// A candidate in the working frame.
struct Candidate {
  Eigen::Matrix3d R;
  Eigen::Vector3d t;
  double focal;
};

using math::abs;
using math::any;
using math::finite;
using math::horner_fixed;
using math::kLanes;
using math::LaneMask;
using math::Lanes;
using math::MaskOf;
using math::max;
using math::select;
using math::sqrt;

using generated::kEliminated;
using generated::kTemplateCols;
using generated::kTemplateRows;

enum class AttemptResult { kSolved, kRankDeficient };

// --- degeneracy (Sec. 4.4) ---------------------------------------------------------

// D (rows scaled to unit length) with no 3-row subset of volume above this
// is (close to) rank 2: some solution has a rotation quaternion [0, *, *, 0],
// i.e. qx, qy at infinity, and the frame must be rotated (Sec. 4.4).
constexpr double kDegenerateVolume = 1e-3;
// No 2-row subset of area above this: rank(D) <= 1, unsolvable (Sec. 4.4).
constexpr double kRankOneArea = 1e-10;
// Normalised world points closer than this (or collinear to this level),
// plus their rounding error, leave the pose undetermined.
constexpr double kWorldDegenerate = 1e-8;

// Largest volume of 3 and area of 2 unit-scaled rows of D: 0 when rank(D) is
// below 3 resp. 2, up to 1 for orthogonal rows.
void degeneracy_measures(const Problem& p, double* volume, double* area) {
  double d[4][3];
  generated::compute_degeneracy_matrix(p.x, p.y, p.X, d);
  Eigen::Vector3d rows[4];
  double max_norm = 0.0;
  for (int r = 0; r < 4; ++r) {
    rows[r] = Eigen::Vector3d(d[r][0], d[r][1], d[r][2]);
    max_norm = std::max(max_norm, rows[r].norm());
  }
  for (Eigen::Vector3d& row : rows) {
    const double n = row.norm();
    // Rows that vanish up to rounding stay zero rather than become noise.
    row = n > 1e-12 * max_norm ? Eigen::Vector3d(row / n) : Eigen::Vector3d::Zero();
  }
  *volume = *area = 0.0;
  for (int a = 0; a < 4; ++a) {
    for (int b = a + 1; b < 4; ++b) {
      const Eigen::Vector3d cross = rows[a].cross(rows[b]);
      *area = std::max(*area, cross.norm());
      for (int c = b + 1; c < 4; ++c) *volume = std::max(*volume, std::abs(cross.dot(rows[c])));
    }
  }
}

// The plane through the triple of largest area of the (normalised) world
// points: its normal (unnormalised, twice the area) and the triple's first
// point.
struct LargestTriangle {
  Eigen::Vector3d normal = Eigen::Vector3d::Zero();
  int origin = 0;
};

// Coincident or collinear (normalised) world points, up to tolerance. Fills
// *largest (when not degenerate).
bool world_points_degenerate(const Eigen::Vector3d Xn[4], double tolerance,
                             LargestTriangle* largest) {
  double max_area2 = 0.0;
  for (int a = 0; a < 4; ++a) {
    for (int b = a + 1; b < 4; ++b) {
      if (!((Xn[a] - Xn[b]).norm() > tolerance)) return true;
      for (int c = b + 1; c < 4; ++c) {
        const Eigen::Vector3d n = (Xn[b] - Xn[a]).cross(Xn[c] - Xn[a]);
        if (n.squaredNorm() > max_area2) {
          max_area2 = n.squaredNorm();
          largest->normal = n;
          largest->origin = a;
        }
      }
    }
  }
  return !(std::sqrt(max_area2) > tolerance);
}

// --- planes seen head-on -----------------------------------------------------------

// World points farther than this from their plane (normalised units) are not
// coplanar; below kCoplanar they are coplanar up to rounding.
constexpr double kNearPlanar = 1e-3;
constexpr double kCoplanar = 1e-9;

// How far the image of a plane is from an affine image of it: the residual of
// the least-squares affine map from the 4 points' plane coordinates to their
// image points, relative to the spread of the image points (both normalised).
// It is first order in the perspective part of the plane's homography, i.e.
// in sin(tilt) * extent / depth: 0 for a plane seen head-on (or from far
// away), where the focal trades off against the depth. Returns -1 when the
// points are not (nearly) coplanar; *distance = their largest distance from
// the plane of the largest triangle.
double plane_perspective(const Eigen::Vector3d Xn[4], const LargestTriangle& largest,
                         const double x[4], const double y[4], double* distance) {
  const Eigen::Vector3d normal = largest.normal.normalized();
  const int origin = largest.origin;
  *distance = 0.0;
  for (int i = 0; i < 4; ++i) {
    *distance = std::max(*distance, std::abs(normal.dot(Xn[i] - Xn[origin])));
  }
  if (!(*distance <= kNearPlanar)) return -1.0;
  // In plane coordinates P_i, the residual of the affine fit lies in the left
  // null space of A = [P_i^T 1] (4x3, rank 3: one dimension), spanned by the
  // cofactors n_i = (-1)^i det(A without row i), i.e. the signed areas of the
  // triangles of the other three points: residual = n (n^T b) / |n|^2.
  const Eigen::Vector3d e1 = normal.unitOrthogonal(), e2 = normal.cross(e1);
  Eigen::Vector2d P[4];
  for (int i = 0; i < 4; ++i) P[i] = Eigen::Vector2d(e1.dot(Xn[i]), e2.dot(Xn[i]));
  const auto area = [&P](int a, int b, int c) {
    const Eigen::Vector2d u = P[b] - P[a], v = P[c] - P[a];
    return u.x() * v.y() - u.y() * v.x();
  };
  const double n[4] = {area(1, 2, 3), -area(0, 2, 3), area(0, 1, 3), -area(0, 1, 2)};
  double nx = 0.0, ny = 0.0, nn = 0.0, mx = 0.0, my = 0.0;
  for (int i = 0; i < 4; ++i) {
    nx += n[i] * x[i];
    ny += n[i] * y[i];
    nn += n[i] * n[i];
    mx += 0.25 * x[i];
    my += 0.25 * y[i];
  }
  double spread = 0.0;
  for (int i = 0; i < 4; ++i) spread += (x[i] - mx) * (x[i] - mx) + (y[i] - my) * (y[i] - my);
  if (!(nn > 0.0) || !(spread > 0.0)) return -1.0;
  return std::sqrt((nx * nx + ny * ny) / (nn * spread));
}

// --- elimination template ----------------------------------------------------------

// Relative pivot size below which the template is treated as rank deficient.
constexpr double kPivotRatio = 1e-13;

// Divides the coefficients by their largest magnitude; false if all vanish.
template <int kSize>
bool scale_to_unit(double* c) {
  Eigen::Map<Eigen::Matrix<double, kSize, 1>> v(c);
  // NaN-propagating (maxCoeff would skip NaNs): a NaN makes the sum NaN.
  const double scale = v.cwiseAbs().maxCoeff();
  if (!(scale > 0.0) || !std::isfinite(scale) || !std::isfinite(v.sum())) return false;
  v *= 1.0 / scale;
  return true;
}

// row[r] -= (row[r][k] / pivot) * pivot_row on columns >= kFirstColumn, for
// the rows r in [begin, end). In the first 4 columns, where the template is
// still sparse, rows whose entry in column k is zero are skipped; further on
// nearly every row has one, and the test (a poorly predicted branch) would
// cost more than it saves (an update by a zero factor changes nothing).
// kSearch: the pivot of column k + 1 among these rows is found too (*next:
// the first of largest magnitude, *best its magnitude), while the rows are at
// hand rather than in a second pass.
template <int kFirstColumn, bool kSearch>
inline __attribute__((always_inline)) void eliminate_range(double** row, int k, int begin, int end,
                                                           const double* __restrict pivot_row,
                                                           double inv, int* next, double* best) {
  static_assert(generated::kTemplateStride % 4 == 0, "row length: whole vectors");
  for (int r = begin; r < end; ++r) {
    double* __restrict target = row[r];
    if (kFirstColumn >= 4 || target[k] != 0.0) {
      const double f = target[k] * inv;
      for (int c = kFirstColumn; c < generated::kTemplateStride; ++c) {
        target[c] -= f * pivot_row[c];
      }
    }
    if (kSearch) {
      // Branch-free (which row wins is hard to predict).
      const double v = std::abs(target[k + 1]);
      const bool larger = v > *best;
      *best = larger ? v : *best;
      *next = larger ? r : *next;
    }
  }
  // A NaN in the first row leaves no pivot (as a search from it would).
  if (kSearch && begin < end && std::isnan(row[begin][k + 1])) *best = row[begin][k + 1];
}

// The rows r >= first other than k; the pivot of column k + 1 (rows > k).
template <int kFirstColumn>
inline __attribute__((always_inline)) void eliminate_rows(double** row, int k, int first,
                                                          const double* __restrict pivot_row,
                                                          double inv, int* next, double* best) {
  eliminate_range<kFirstColumn, false>(row, k, first, k, pivot_row, inv, next, best);
  *best = -1.0;  // below any magnitude: the first row is taken
  eliminate_range<kFirstColumn, true>(row, k, std::max(first, k + 1), kTemplateRows, pivot_row, inv,
                                      next, best);
}

// Eliminates the columns of degree >= 5 (partial pivoting); the bottom 5
// rows are then the quartics, brought to G-J form on the quartic columns.
// red = the first 4 quartics' basis coefficients.
bool reduce_template(generated::TemplateMatrix& T, double red[4][10]) {
  constexpr int kQuartic = kEliminated;        // first quartic row / column
  constexpr int kBasis = kTemplateCols - 10;   // first basis column
  double* row[kTemplateRows];  // row permutation instead of copying rows
  for (int r = 0; r < kTemplateRows; ++r) row[r] = T.data() + r * generated::kTemplateStride;
  double max_pivot = 0.0;
  // The pivot of column 0; those of the next columns come with the elimination.
  int p = 0;
  double best = std::abs(row[0][0]);
  for (int r = 1; r < kTemplateRows; ++r) {
    const double v = std::abs(row[r][0]);
    if (v > best) {
      best = v;
      p = r;
    }
  }
  for (int k = 0; k < kTemplateRows; ++k) {
    max_pivot = std::max(max_pivot, best);
    if (!(best > kPivotRatio * max_pivot)) return false;
    std::swap(row[k], row[p]);
    const double* __restrict pivot_row = row[k];
    const double inv = 1.0 / pivot_row[k];
    // High-degree columns: rows below only; quartic columns: all quartic rows.
    // Columns left of k are zero in the pivot row (and never read again), so
    // the update starts at k rounded down to a multiple of 4: a compile-time
    // trip count that vectorises cleanly.
    const int first = k < kQuartic ? k + 1 : kQuartic;
    switch (k >> 2) {
      case 0: eliminate_rows<0>(row, k, first, pivot_row, inv, &p, &best); break;
      case 1: eliminate_rows<4>(row, k, first, pivot_row, inv, &p, &best); break;
      case 2: eliminate_rows<8>(row, k, first, pivot_row, inv, &p, &best); break;
      case 3: eliminate_rows<12>(row, k, first, pivot_row, inv, &p, &best); break;
      default: eliminate_rows<16>(row, k, first, pivot_row, inv, &p, &best); break;
    }
  }
  for (int q = 0; q < 4; ++q) {
    const double inv = 1.0 / row[kQuartic + q][kQuartic + q];
    for (int j = 0; j < 10; ++j) red[q][j] = row[kQuartic + q][kBasis + j] * inv;
  }
  return true;
}

// --- action matrix -----------------------------------------------------------------

// The action matrix of multiplication by qx, as the 4x4 polynomial pencil
// M(qx) whose determinant is the monic degree-10 polynomial in qx (both
// generated): from the F(qx, qy) parameters, the four sextic minors, their
// quintic reductions and the eliminated template. kRankDeficient when a
// step's matrix or coefficients degenerate (then another frame is tried).
AttemptResult action_matrix(const Problem& p, double fp[4][generated::kRowParams],
                            double M[4][4][5], double charpoly[11]) {
  generated::compute_f_params(p.x, p.y, p.X, fp);
  double minors[4][generated::kSexticSize];
  generated::compute_minors(fp, minors);
  // Unit-scaled minors; the one with the largest top coefficient is the base
  // whose multiples cancel the others' top forms.
  int base = 0;
  for (int k = 0; k < 4; ++k) {
    if (!scale_to_unit<generated::kSexticSize>(minors[k])) return AttemptResult::kRankDeficient;
    if (std::abs(minors[k][generated::kTopIndex]) > std::abs(minors[base][generated::kTopIndex])) {
      base = k;
    }
  }
  if (!(std::abs(minors[base][generated::kTopIndex]) > 0.0)) return AttemptResult::kRankDeficient;
  double quintics[3][generated::kQuinticSize];
  generated::reduce_minors(minors, base, quintics);
  for (auto& q : quintics) {
    if (!scale_to_unit<generated::kQuinticSize>(q)) return AttemptResult::kRankDeficient;
  }

  generated::TemplateMatrix T;
  generated::fill_template(minors[base], quintics, T);
  double red[4][10];
  if (!reduce_template(T, red)) return AttemptResult::kRankDeficient;
  generated::fill_pencil(red, M);
  generated::pencil_determinant(M, charpoly);
  for (int i = 0; i <= 10; ++i) {
    if (!std::isfinite(charpoly[i])) return AttemptResult::kRankDeficient;
  }
  return AttemptResult::kSolved;
}

// --- real roots of det M(qx): math/sturm.h -----------------------------------------

// --- per-root recovery -------------------------------------------------------------

// Working-frame focal lengths below this are the trivial (f = 0) solutions of
// coplanar points (Sec. 3.3); image coordinates are normalised to O(1).
constexpr double kMinFocal = 1e-6;

// M(qx) (4x4) from the pencil's polynomial entries.
template <class T>
void evaluate_pencil(const double M[4][4][5], T qx, T Mq[4][4]) {
  for (int r = 0; r < 4; ++r) {
    Mq[r][0] = horner_fixed<generated::kPencilDegree[0]>(M[r][0], qx);
    Mq[r][1] = horner_fixed<generated::kPencilDegree[1]>(M[r][1], qx);
    Mq[r][2] = horner_fixed<generated::kPencilDegree[2]>(M[r][2], qx);
    Mq[r][3] = horner_fixed<generated::kPencilDegree[3]>(M[r][3], qx);
  }
}

// Null vector u of a rank-3 4x4 matrix A: the largest of the generalised
// cross products (cofactor vectors) of its four row triples.
template <class T>
void null_vector4(const T A[4][4], T u[4]) {
  // 2x2 minors m[p][q] of row pair kPairs[3 + p] (rows (1,2), (1,3), (2,3))
  // on column pair kPairs[q].
  constexpr int kPairs[6][2] = {{0, 1}, {0, 2}, {0, 3}, {1, 2}, {1, 3}, {2, 3}};
  T m[3][6];
  for (int p = 0; p < 3; ++p) {
    const int r0 = kPairs[3 + p][0], r1 = kPairs[3 + p][1];
    for (int q = 0; q < 6; ++q) {
      const int c0 = kPairs[q][0], c1 = kPairs[q][1];
      m[p][q] = A[r0][c0] * A[r1][c1] - A[r0][c1] * A[r1][c0];
    }
  }
  // Triples {0,1,2}, {0,1,3}, {0,2,3}, {1,2,3} as (first row a, pair p of
  // the others). Cofactors: n_j = (-1)^j det(columns other than j), each
  // expanded along row a.
  constexpr int kTriples[4][2] = {{0, 0}, {0, 1}, {0, 2}, {1, 2}};
  T best = T{} - 1.0;
  for (int k = 0; k < 4; ++k) {
    const int a = kTriples[k][0];
    const T* mm = m[kTriples[k][1]];
    const T n[4] = {A[a][1] * mm[5] - A[a][2] * mm[4] + A[a][3] * mm[3],
                    -(A[a][0] * mm[5] - A[a][2] * mm[2] + A[a][3] * mm[1]),
                    A[a][0] * mm[4] - A[a][1] * mm[2] + A[a][3] * mm[0],
                    -(A[a][0] * mm[3] - A[a][1] * mm[1] + A[a][2] * mm[0])};
    const T norm2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2] + n[3] * n[3];
    const auto larger = norm2 > best;
    for (int j = 0; j < 4; ++j) u[j] = k == 0 ? n[j] : select(larger, n[j], u[j]);
    best = select(larger, norm2, best);
  }
}

// (fc, fs, qy) for a root qx given the null vector u of M(qx): u = [1, qy,
// qy^2, qy^3] up to scale gives qy by least squares on the ratios; [fc, fs, 1]
// spans the null space of F(qx, qy) (Sec. 4.3), least squares [F0 F1] (fc,
// fs) = -F2 by the normal equations (the accuracy check and the polishing
// catch the rare ill-conditioned case). Returns where this is defined.
template <class T>
MaskOf<T> unknowns_from_null_vector(const double fp[4][generated::kRowParams], T qx, const T u[4],
                                    T z[4]) {
  const T den = u[0] * u[0] + u[1] * u[1] + u[2] * u[2];
  const T qy = (u[1] * u[0] + u[2] * u[1] + u[3] * u[2]) / den;
  const T d = qx * qx - qy * qy, m = qx * qy, c = 1.0 - qx * qx - qy * qy;
  T a11 = T{} + 0.0, a12 = a11, a22 = a11, r1 = a11, r2 = a11;
  for (int r = 0; r < 4; ++r) {
    const double* q = fp[r];
    const T f0 = q[0] + q[1] * qx + q[2] * qy + q[3] * d + q[4] * m;
    const T f1 = q[5] + q[6] * qx + q[7] * qy + q[8] * d + q[9] * m;
    const T f2 = q[10] * qx + q[11] * qy + q[12] * c;
    a11 += f0 * f0;
    a12 += f0 * f1;
    a22 += f1 * f1;
    r1 -= f0 * f2;
    r2 -= f1 * f2;
  }
  const T det = a11 * a22 - a12 * a12;
  const T inv_det = 1.0 / det;
  z[0] = (a22 * r1 - a12 * r2) * inv_det;
  z[1] = (a11 * r2 - a12 * r1) * inv_det;
  z[2] = qx;
  z[3] = qy;
  return (den > 0.0) & (det > 0.0) & finite(z[0]) & finite(z[1]) & finite(qy) &
         (z[0] * z[0] + z[1] * z[1] > kMinFocal * kMinFocal);
}

// A working-frame camera and how well it fits: the largest error of the 7
// used coordinates (NaN if undefined), the error of the filtering coordinate
// y_4 and whether all 4 points are in front (all in normalised image units).
template <class T>
struct CameraFit {
  T R[3][3], t[3], focal;
  T used_error, filter_error;
  MaskOf<T> in_front;
};

// Pose and focal from z = (fc, fs, qx, qy) (Eq. 8-11), then t by least
// squares on the 7 image coordinate constraints. Returns where the camera is
// finite.
template <class T>
MaskOf<T> recover_camera(const Problem& p, const T z[4], CameraFit<T>* cam) {
  const T fc = z[0], fs = z[1], qx = z[2], qy = z[3];
  const T focal = sqrt(fc * fc + fs * fs);  // normalised: no overflow
  // R = R(z, theta) R_rho, R_rho from the quaternion [1, qx, qy, 0] / norm.
  const T s = 1.0 / (1.0 + qx * qx + qy * qy);
  const T R_rho[3][3] = {{1.0 + qx * qx - qy * qy, 2.0 * qx * qy, 2.0 * qy},
                         {2.0 * qx * qy, 1.0 - qx * qx + qy * qy, -2.0 * qx},
                         {-2.0 * qy, 2.0 * qx, 1.0 - qx * qx - qy * qy}};
  // Reciprocals once: divisions are slow.
  const T inv_focal = 1.0 / focal;
  const T c = fc * inv_focal * s, sn = fs * inv_focal * s;
  T(&R)[3][3] = cam->R;
  for (int j = 0; j < 3; ++j) {
    R[0][j] = c * R_rho[0][j] - sn * R_rho[1][j];
    R[1][j] = sn * R_rho[0][j] + c * R_rho[1][j];
    R[2][j] = s * R_rho[2][j];
  }

  // f (RX + t)_x = x (RX + t)_z for x_1..x_4 and likewise y_1..y_3: rows
  // [f, 0, -x_i] and [0, f, -y_i]; the normal equations solved in closed form.
  T RX[4][3];
  T b0 = T{} + 0.0, b1 = b0, b2 = b0;
  double sx = 0, sy = 0, sxx = 0;
  for (int i = 0; i < 4; ++i) {
    for (int r = 0; r < 3; ++r) {
      RX[i][r] = R[r][0] * p.X[i][0] + R[r][1] * p.X[i][1] + R[r][2] * p.X[i][2];
    }
    const T ex = p.x[i] * RX[i][2] - focal * RX[i][0];
    sx += p.x[i];
    sxx += p.x[i] * p.x[i];
    b0 += focal * ex;
    b2 -= p.x[i] * ex;
    if (i < 3) {
      const T ey = p.y[i] * RX[i][2] - focal * RX[i][1];
      sy += p.y[i];
      sxx += p.y[i] * p.y[i];
      b1 += focal * ey;
      b2 -= p.y[i] * ey;
    }
  }
  // [[4f^2, 0, -f sx], [0, 3f^2, -f sy], [-f sx, -f sy, sxx]] t = b.
  const double schur = sxx - sx * sx / 4.0 - sy * sy / 3.0;
  T(&t)[3] = cam->t;
  t[2] = (b2 + (0.25 * sx * b0 + (1.0 / 3.0) * sy * b1) * inv_focal) * (1.0 / schur);
  const T inv_focal2 = inv_focal * inv_focal;
  t[0] = (b0 + focal * sx * t[2]) * (0.25 * inv_focal2);
  t[1] = (b1 + focal * sy * t[2]) * ((1.0 / 3.0) * inv_focal2);
  // A root that did not converge to a solution of the 7 constraints is no
  // solution at all, whatever the filter says (NaN errors stay NaN): max
  // (which drops NaNs) plus a sum that keeps them.
  T used = T{} + 0.0, sum = used;
  MaskOf<T> in_front = t[2] == t[2];  // all true
  for (int i = 0; i < 4; ++i) {
    const T q0 = RX[i][0] + t[0], q1 = RX[i][1] + t[1], q2 = RX[i][2] + t[2];
    const T iz = focal / q2;
    const T ex = abs(q0 * iz - p.x[i]);
    used = max(used, ex);
    sum += ex;
    if (i < 3) {
      const T ey = abs(q1 * iz - p.y[i]);
      used = max(used, ey);
      sum += ey;
    } else {
      cam->filter_error = abs(q1 * iz - p.y[i]);
    }
    in_front = in_front & (q2 > 0.0);
  }
  cam->used_error = select(finite(sum), used, T{} + std::numeric_limits<double>::quiet_NaN());
  cam->in_front = in_front;
  cam->focal = focal;
  return (focal > kMinFocal) & finite(focal) & (std::abs(schur) > 0.0) & finite(t[0]) &
         finite(t[1]) & finite(t[2]);
}

// Lane l of a camera.
CameraFit<double> lane_of(const CameraFit<Lanes>& cam, int l) {
  CameraFit<double> out;
  for (int r = 0; r < 3; ++r) {
    for (int j = 0; j < 3; ++j) out.R[r][j] = cam.R[r][j][l];
    out.t[r] = cam.t[r][l];
  }
  out.focal = cam.focal[l];
  out.used_error = cam.used_error[l];
  out.filter_error = cam.filter_error[l];
  out.in_front = cam.in_front[l] != 0;
  return out;
}

Candidate candidate_of(const CameraFit<double>& cam) {
  Candidate c;
  for (int r = 0; r < 3; ++r) {
    for (int j = 0; j < 3; ++j) c.R(r, j) = cam.R[r][j];
    c.t(r) = cam.t[r];
  }
  c.focal = cam.focal;
  return c;
}

// --- polishing and filter ----------------------------------------------------------

// Newton iterations when polishing a root (more for the cluster roots of
// planes seen nearly head-on, which start farther off), and the relative step
// below which it has converged.
constexpr int kPolishIterations = 3;
constexpr int kClusterPolishIterations = 12;
constexpr int kPolishPatience = 3;
constexpr double kPolishConverged = 1e-9;
// Largest error of the 7 used coordinates (normalised image units, ~1e-12
// for converged roots) for a candidate to count as a solution.
constexpr double kConsistency = 1e-9;
// Below this error a root is accepted without polishing.
constexpr double kAccurate = 1e-12;
// With the filter on, a root whose camera already fits the 7 used coordinates
// to this level but misses the filtering coordinate by twice the threshold is
// dropped without polishing: polishing moves the camera by about the error of
// the 7 coordinates, far less than the margin.
constexpr double kPrefilterConsistency = 1e-5;

// Solves A z = b (4x4) by Gaussian elimination with partial pivoting, in
// every lane; A and b are overwritten. Returns where it succeeded (nonzero
// pivots, finite z).
LaneMask solve4(Lanes A[4][4], Lanes b[4], Lanes z[4]) {
  LaneMask ok = LaneMask{} - 1;
  for (int k = 0; k < 4; ++k) {
    // The first row of largest magnitude (as a scalar search would pick),
    // swapped into row k; columns left of k are never read again.
    Lanes largest = abs(A[k][k]);
    LaneMask pivot[4] = {};
    for (int r = k + 1; r < 4; ++r) {
      const Lanes v = abs(A[r][k]);
      const LaneMask larger = v > largest;
      for (int q = k + 1; q < r; ++q) pivot[q] &= ~larger;
      pivot[r] = larger;
      largest = select(larger, v, largest);
    }
    for (int r = k + 1; r < 4; ++r) {
      for (int c = k; c < 4; ++c) {
        const Lanes top = A[k][c];
        A[k][c] = select(pivot[r], A[r][c], top);
        A[r][c] = select(pivot[r], top, A[r][c]);
      }
      const Lanes top = b[k];
      b[k] = select(pivot[r], b[r], top);
      b[r] = select(pivot[r], top, b[r]);
    }
    ok &= A[k][k] != 0.0;
    for (int r = k + 1; r < 4; ++r) {
      const Lanes f = A[r][k] / A[k][k];
      for (int c = k + 1; c < 4; ++c) A[r][c] -= f * A[k][c];
      b[r] -= f * b[k];
    }
  }
  for (int k = 3; k >= 0; --k) {
    Lanes v = b[k];
    for (int c = k + 1; c < 4; ++c) v -= A[k][c] * z[c];
    z[k] = v / A[k][k];
  }
  return ok & finite(z[0]) & finite(z[1]) & finite(z[2]) & finite(z[3]);
}

// |v|^2, summed pairwise as Eigen's squaredNorm of a Vector4d (which the
// polishing used on one root at a time): (v0^2 + v2^2) + (v1^2 + v3^2).
inline Lanes squared_norm(const Lanes v[4]) {
  const Lanes high0 = v[2] * v[2], high1 = v[3] * v[3];
  return (high0 + v[0] * v[0]) + (high1 + v[1] * v[1]);
}

// Residual and Jacobian of the quadruple constraints F(qx, qy) [fc, fs, 1]^T
// as a square system in z = (fc, fs, qx, qy).
void quadruple_residual(const double fp[4][generated::kRowParams], const Lanes z[4], Lanes r[4],
                        Lanes J[4][4]) {
  const Lanes fc = z[0], fs = z[1], x = z[2], y = z[3];
  const Lanes d = x * x - y * y, m = x * y, c = 1.0 - x * x - y * y;
  for (int k = 0; k < 4; ++k) {
    const double* p = fp[k];
    const Lanes f0 = p[0] + p[1] * x + p[2] * y + p[3] * d + p[4] * m;
    const Lanes f1 = p[5] + p[6] * x + p[7] * y + p[8] * d + p[9] * m;
    r[k] = f0 * fc + f1 * fs + p[10] * x + p[11] * y + p[12] * c;
    J[k][0] = f0;
    J[k][1] = f1;
    J[k][2] = (p[1] + 2 * p[3] * x + p[4] * y) * fc + (p[6] + 2 * p[8] * x + p[9] * y) * fs +
              p[10] - 2 * p[12] * x;
    J[k][3] = (p[2] - 2 * p[3] * y + p[4] * x) * fc + (p[7] - 2 * p[8] * y + p[9] * x) * fs +
              p[11] - 2 * p[12] * y;
  }
}

// Newton on the quadruple constraints, in the lanes of active (the others
// are left alone): sharpens a root found through the univariate polynomial,
// whose coefficients limit accuracy when roots cluster. monotone: a step that
// increases the residual ends the polishing; otherwise (cluster roots, whose
// first steps may overshoot before Newton settles) the steps go on until
// kPolishPatience steps in a row fail to lower the least residual, and the
// point of least residual is kept. Several roots side by side: their long
// dependent chains (divisions) overlap.
void polish(const double fp[4][generated::kRowParams], int iterations, bool monotone,
            LaneMask active, Lanes z[4]) {
  Lanes current[4], r[4], J[4][4];
  for (int j = 0; j < 4; ++j) current[j] = z[j];
  quadruple_residual(fp, current, r, J);
  Lanes norm = squared_norm(r), best = norm;
  LaneMask last_best = LaneMask{};  // steps done when the least residual was reached
  for (int it = 0; it < iterations; ++it) {
    active &= (norm > 0.0) & ((LaneMask{} + it) - last_best < kPolishPatience);
    if (!any(active)) break;
    Lanes step[4], next[4];
    active &= solve4(J, r, step);  // J, r used up
    for (int j = 0; j < 4; ++j) next[j] = current[j] - step[j];
    // Quadratic convergence: the next step would be below rounding.
    const LaneMask converged = active & (squared_norm(step) <= kPolishConverged * kPolishConverged *
                                                                   (1.0 + squared_norm(next)));
    for (int j = 0; j < 4; ++j) z[j] = select(converged, next[j], z[j]);
    active &= ~converged;
    if (!any(active)) break;
    quadruple_residual(fp, next, r, J);
    const Lanes norm_next = squared_norm(r);
    if (monotone) active &= norm_next < norm;
    for (int j = 0; j < 4; ++j) current[j] = select(active, next[j], current[j]);
    norm = select(active, norm_next, norm);
    const LaneMask improved = active & (norm < best);
    best = select(improved, norm, best);
    for (int j = 0; j < 4; ++j) z[j] = select(improved, current[j], z[j]);
    last_best = (improved & (it + 1)) | (~improved & last_best);
  }
}

// --- one working frame -------------------------------------------------------------

// Planes seen nearly head-on (diagnosis of issue #15): at zero tilt the focal
// trades off against the depth, F(qx, qy) drops to rank 1 at the true
// rotation and the true root becomes a 4-fold root of det M(qx). Near it the
// true root sits in a cluster of 4 whose spread shrinks with the tilt. The
// coefficients of det M(qx) are accurate to rounding (checked against a
// quad-precision elimination of the same problems), but rounding alone moves
// a 4-fold cluster by about eps^(1/4) ~ 1e-4: its roots come out 1e-5..1e-3
// off, or as complex pairs and are lost to the real-root search. From 1e-3
// off, Newton on the quadruple constraints still converges to the true root.
// So for such inputs (ClusterTreatment) every root is polished longer and
// duplicates are dropped; closest to head-on, the real roots of p' whose p
// is nearly zero (a complex pair a +- bi with small b: p(a) ~ -p''(a) b^2 / 2)
// are tried as well.
struct ClusterTreatment {
  bool polish_all = false;        // every root polished, longer; duplicates dropped
  bool stationary_roots = false;  // the roots of p' next to near-real pairs tried too
};
//
// A root of p' is tried when the pair's estimated b is below this (relative
// to max(1, |a|)).
constexpr double kClusterPairWidth = 1e-2;
// Planes whose perspective measure (plane_perspective) is below this get
// every root polished; below kStationaryPerspective the roots of p' are
// tried too (measured on the tilt buckets of bench_solver.py: they find
// true roots only below about 2 degrees of tilt, and cost a second root
// search).
constexpr double kClusterPerspective = 0.02;
constexpr double kStationaryPerspective = 2e-3;
// A real root that fits the 7 coordinates worse than this before polishing
// is the trace of a cluster moved by rounding: then the plane is solved in a
// second frame too (see solve_p35p).
constexpr double kClusterRounding = 1e-6;
// Coplanar points with a perspective measure below this: the focal is not
// determined (kFocalUnobservable).
constexpr double kUnobservablePerspective = 1e-5;
// Polished roots closer than this (relative) are one solution.
constexpr double kSameRoot = 1e-7;

// The real roots of p' (p monic of degree 10) next to which p has a complex
// pair with small imaginary part or a nearly double real root, appended to
// roots[*count, ...) (at most 20 in all).
void add_cluster_roots(const double p[11], double roots[20], int* count) {
  // x p'(x) / 10: monic of degree 10, its roots those of p' and 0.
  double xdp[11];
  xdp[0] = 0.0;
  for (int i = 1; i <= 10; ++i) xdp[i] = i * p[i] * 0.1;
  double stationary[10];
  const int num_stationary = math::real_roots_degree10(xdp, stationary);
  double d2[9];  // p'' / 2
  for (int i = 0; i < 9; ++i) d2[i] = 0.5 * (i + 2) * (i + 1) * p[i + 2];
  const int num_real = *count;
  for (int k = 0; k < num_stationary && *count < 20; ++k) {
    const double a = stationary[k];
    const double scale = std::max(1.0, std::abs(a));
    const double pa = math::horner(p, 10, a), half_d2 = math::horner(d2, 8, a);
    // b^2 ~ |p(a) / (p''(a) / 2)|.
    if (!(std::abs(pa) <=
          kClusterPairWidth * kClusterPairWidth * scale * scale * std::abs(half_d2))) {
      continue;
    }
    bool known = false;
    for (int r = 0; r < num_real && !known; ++r) {
      known = std::abs(roots[r] - a) <= kSameRoot * scale;
    }
    if (!known) roots[(*count)++] = a;
  }
}

// One working-frame problem, along the paper's steps: action matrix, its
// eigenvalues qx as the real roots of det M(qx), per root the unknowns and the
// camera, polishing and the filter. filter, epsilon: the P3.5P filter
// (options.filter, options.epsilon); cluster: how a plane seen nearly
// head-on is treated (see above). Writes the candidates (at most 10) to
// out[0, *count) and whether some real root fit the 7 coordinates worse than
// kClusterRounding before polishing to *rounded.
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
// All the arithmetic of a solve, inlined (flatten): AVX2/FMA where the CPU
// has it (chosen at load time), baseline x86-64 otherwise.
__attribute__((target_clones("arch=x86-64-v3", "default"), flatten))
#endif
AttemptResult solve_working_frame(const Problem& p, bool filter, double epsilon,
                                  ClusterTreatment cluster, Candidate out[10], int* count,
                                  bool* rounded) {
  *count = 0;
  *rounded = false;
  double fp[4][generated::kRowParams];
  double M[4][4][5];
  double charpoly[11];
  if (action_matrix(p, fp, M, charpoly) != AttemptResult::kSolved) {
    return AttemptResult::kRankDeficient;
  }

  double roots[20];
  int num_roots = math::real_roots_degree10(charpoly, roots);
  const int num_real = num_roots;
  if (cluster.stationary_roots) add_cluster_roots(charpoly, roots, &num_roots);
  double accepted[10][4];  // polished (fc, fs, qx, qy) of the candidates
  // The roots kLanes at a time through (fc, fs, qx, qy) to cameras, then the
  // accuracy and filter decisions root by root.
  for (int first = 0; first < num_roots; first += kLanes) {
    const int n = std::min(kLanes, num_roots - first);
    Lanes qx;
    for (int l = 0; l < kLanes; ++l) qx[l] = roots[first + (l < n ? l : 0)];
    Lanes Mq[4][4], u[4], z[4];
    evaluate_pencil(M, qx, Mq);
    null_vector4(Mq, u);
    const LaneMask defined = unknowns_from_null_vector(fp, qx, u, z);
    CameraFit<Lanes> cameras;
    const LaneMask usable = recover_camera(p, z, &cameras) & defined;
    // Most roots are accurate already; the others (with cluster, all) are
    // polished (Newton on the quadruple constraints), side by side, unless the
    // filter is sure to reject them: with the filter on, a root that fits the
    // 7 coordinates well but misses the filtering coordinate by twice the
    // threshold (polishing moves the camera by about the error of the 7
    // coordinates, far less than the margin). Cluster roots (see above) may be
    // far from converged: longer polishing, and that early rejection only of
    // roots that fit the 7 coordinates to kAccurate already (their focal is
    // ill-conditioned: polishing a looser fit can move it far), and they are
    // always polished (a fit to kAccurate can still leave the focal 1e-8 off).
    LaneMask polished = LaneMask{}, rejected = LaneMask{};
    for (int l = 0; l < n; ++l) {
      if (!usable[l]) continue;
      const double used_error = cameras.used_error[l];
      if (first + l < num_real && !(used_error < kClusterRounding)) *rounded = true;
      if (!cluster.polish_all && used_error < kAccurate) continue;
      if (filter && used_error < (cluster.polish_all ? kAccurate : kPrefilterConsistency) &&
          !(cameras.filter_error[l] <= 2.0 * epsilon * cameras.focal[l])) {
        rejected[l] = -1;
      } else {
        polished[l] = -1;
      }
    }
    CameraFit<Lanes> polished_cameras;
    LaneMask polished_usable = LaneMask{};
    if (any(polished)) {
      polish(fp, cluster.polish_all ? kClusterPolishIterations : kPolishIterations,
             !cluster.polish_all, polished, z);
      polished_usable = recover_camera(p, z, &polished_cameras);
    }
    // Then the filter in the working frame (its decision is made again in the
    // input frame on the survivors; the margin covers the rounding of the
    // transform), root by root.
    for (int l = 0; l < n; ++l) {
      if (!usable[l] || rejected[l]) continue;
      const CameraFit<double> cam = lane_of(polished[l] ? polished_cameras : cameras, l);
      if (polished[l] && (!polished_usable[l] || !(cam.used_error < kConsistency))) continue;
      if (filter && !(cam.in_front && cam.filter_error <= (1.0 + 1e-6) * epsilon * cam.focal)) {
        continue;
      }
      if (*count >= 10) continue;
      const double zl[4] = {z[0][l], z[1][l], z[2][l], z[3][l]};
      bool duplicate = false;
      for (int c = 0; c < *count && cluster.polish_all && !duplicate; ++c) {
        double diff = 0.0, size = 1.0;
        for (int j = 0; j < 4; ++j) {
          diff = std::max(diff, std::abs(zl[j] - accepted[c][j]));
          size = std::max(size, std::abs(zl[j]));
        }
        duplicate = diff <= kSameRoot * size;
      }
      if (duplicate) continue;
      std::memcpy(accepted[*count], zl, sizeof zl);
      out[(*count)++] = candidate_of(cam);
    }
  }
  return AttemptResult::kSolved;
}

// Whether cam is (up to rounding) one of solutions[0, end).
bool same_camera_as_any(const CameraPoseFocal& cam, const std::vector<CameraPoseFocal>& solutions,
                        int end) {
  for (int k = 0; k < end; ++k) {
    const CameraPoseFocal& other = solutions[k];
    if (std::abs(cam.focal - other.focal) <= kSameRoot * cam.focal &&
        (cam.R - other.R).norm() <= kSameRoot &&
        (cam.t - other.t).norm() <= kSameRoot * std::max(cam.t.norm(), other.t.norm())) {
      return true;
    }
  }
  return false;
}

Eigen::Matrix3d axis_rotation(int axis, double angle) {
  return Eigen::AngleAxisd(angle, Eigen::Vector3d::Unit(axis)).toRotationMatrix();
}

}  // namespace

int solve_p35p(const std::array<Eigen::Vector2d, 4>& x, const std::array<Eigen::Vector3d, 4>& X,
               const P35POptions& options, std::vector<CameraPoseFocal>* solutions,
               P35PStatus* status) {
  P35PStatus local_status;
  if (status == nullptr) status = &local_status;
  solutions->clear();
  for (int i = 0; i < 4; ++i) {
    if (!x[i].allFinite() || !X[i].allFinite()) {
      *status = P35PStatus::kNonFinite;
      return 0;
    }
  }
  const bool half_y = options.half == HalfCoordinate::Y;

  // Normalisation (for conditioning): image coordinates by their mean
  // magnitude, world points to centroid 0 and mean distance 1.
  double image_scale = 0.0, world_scale = 0.0;
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  for (int i = 0; i < 4; ++i) {
    image_scale += x[i].norm();
    centroid += X[i];
  }
  centroid /= 4.0;
  for (int i = 0; i < 4; ++i) world_scale += (X[i] - centroid).norm();
  image_scale /= 4.0;
  world_scale /= 4.0;
  if (!(image_scale > 0.0) || !(world_scale > 0.0) || !std::isfinite(image_scale) ||
      !std::isfinite(world_scale)) {
    *status = P35PStatus::kDegenerate;
    return 0;
  }

  // Half = Y: swapping the image axes is a reflection; negating world z as
  // well keeps the working-frame rotation proper. Back in the input frame:
  // R = S R' Z, t = S t' with S the axis swap and Z = diag(1, 1, -1).
  Eigen::Matrix3d S = Eigen::Matrix3d::Identity(), Z = Eigen::Matrix3d::Identity();
  if (half_y) {
    S << 0, 1, 0, 1, 0, 0, 0, 0, 1;
    Z(2, 2) = -1.0;
  }
  Problem base;
  Eigen::Vector3d Xn[4];
  for (int i = 0; i < 4; ++i) {
    base.x[i] = (half_y ? x[i](1) : x[i](0)) / image_scale;
    base.y[i] = (half_y ? x[i](0) : x[i](1)) / image_scale;
    Xn[i] = Z * (X[i] - centroid) / world_scale;
  }
  // Centring points far from the origin loses digits: the tolerance grows
  // with the rounding error of the normalised coordinates.
  double max_abs = 0.0;
  for (int i = 0; i < 4; ++i) max_abs = std::max(max_abs, X[i].cwiseAbs().maxCoeff());
  const double tolerance =
      kWorldDegenerate + 64.0 * std::numeric_limits<double>::epsilon() * max_abs / world_scale;
  LargestTriangle largest;
  if (world_points_degenerate(Xn, tolerance, &largest)) {
    *status = P35PStatus::kDegenerate;
    return 0;
  }
  double plane_distance;
  const double perspective = plane_perspective(Xn, largest, base.x, base.y, &plane_distance);
  if (perspective >= 0.0 && perspective < kUnobservablePerspective &&
      plane_distance <= kCoplanar + tolerance) {
    *status = P35PStatus::kFocalUnobservable;
    return 0;
  }
  ClusterTreatment cluster;
  cluster.polish_all = perspective >= 0.0 && perspective < kClusterPerspective;
  cluster.stationary_roots = perspective >= 0.0 && perspective < kStationaryPerspective;

  // Auxiliary world rotations (Sec. 4.4): the first frame whose D is not
  // (nearly) rank 2 is solved; the next is tried if its template turns out
  // rank deficient. When every frame is nearly degenerate, the best is used.
  // Generic angles rather than the paper's 90 degrees about x: axis-aligned
  // rotations keep the symmetry of axis-aligned scenes (e.g. a plane z = c,
  // whose two mirrored solutions then share qx, a double root).
  static const Eigen::Matrix3d kAux[] = {
      Eigen::Matrix3d::Identity(),
      axis_rotation(2, 0.7) * axis_rotation(0, 1.1),
      axis_rotation(1, -0.9) * axis_rotation(0, -0.6),
      axis_rotation(0, M_PI / 2),
  };
  constexpr int kNumAux = 4;
  Problem frames[kNumAux];
  double volume[kNumAux];  // < 0: rank(D) <= 1 in that frame, unusable
  bool tried[kNumAux] = {false, false, false, false};
  bool any_usable = false;
  int evaluated = 0;
  // A plane seen nearly head-on whose first frame shows a cluster moved by
  // rounding (a real root off by more than kClusterRounding) is solved in a
  // second frame: a cluster root lost in one (its spread in qx depends on the
  // frame) is usually found in the other. Solutions of the second frame found
  // by the first are dropped.
  int solved_frames = 0, first_solution = 0;
  for (int attempt = 0; attempt < kNumAux; ++attempt) {
    // Next frame: the first untried one whose D has rank 3, else the best
    // untried one (frames are set up and measured only when needed).
    int pick = -1;
    for (int f = 0; f < kNumAux && pick < 0; ++f) {
      if (tried[f]) continue;
      if (f >= evaluated) {
        frames[f] = base;
        for (int i = 0; i < 4; ++i) {
          const Eigen::Vector3d Xr = kAux[f] * Xn[i];
          for (int c = 0; c < 3; ++c) frames[f].X[i][c] = Xr(c);
        }
        double area;
        degeneracy_measures(frames[f], &volume[f], &area);
        if (!(area > kRankOneArea)) volume[f] = -1.0;
        any_usable = any_usable || volume[f] >= 0.0;
        evaluated = f + 1;
      }
      if (volume[f] >= kDegenerateVolume) pick = f;
    }
    if (pick < 0) {
      for (int f = 0; f < kNumAux; ++f) {
        if (!tried[f] && volume[f] >= 0.0 && (pick < 0 || volume[f] > volume[pick])) pick = f;
      }
    }
    if (pick < 0) break;
    tried[pick] = true;

    // Working frame -> input frame: R = S R' aux Z, t = world_scale S t' - R c.
    const Eigen::Matrix3d to_input = kAux[pick] * Z;
    const int fcoord = half_y ? 0 : 1;
    Candidate candidates[10];
    int num_candidates = 0;
    bool rounded = false;
    const AttemptResult result =
        solve_working_frame(frames[pick], options.filter, options.epsilon, cluster, candidates,
                            &num_candidates, &rounded);
    for (int k = 0; k < num_candidates; ++k) {
      const Candidate& c = candidates[k];
      CameraPoseFocal cam;
      cam.R = S * c.R * to_input;
      cam.t = world_scale * (S * c.t) - cam.R * centroid;
      cam.focal = c.focal * image_scale;
      // The filtering coordinate of the 4th point, in the input frame.
      const Eigen::Vector3d p4 = cam.R * X[3] + cam.t;
      cam.residual = std::abs(cam.focal * p4(fcoord) / p4(2) - x[3](fcoord));
      if (!cam.R.allFinite() || !cam.t.allFinite() || !std::isfinite(cam.focal) ||
          !std::isfinite(cam.residual)) {
        continue;
      }
      if (options.filter) {
        if (!(cam.residual <= options.epsilon * cam.focal)) continue;
        bool in_front = true;
        for (int i = 0; i < 4; ++i) in_front = in_front && (cam.R * X[i] + cam.t)(2) > 0.0;
        if (!in_front) continue;
      }
      if (!same_camera_as_any(cam, *solutions, first_solution)) solutions->push_back(cam);
    }
    if (result == AttemptResult::kSolved &&
        (++solved_frames == 2 || !cluster.polish_all || !rounded)) {
      break;
    }
    first_solution = static_cast<int>(solutions->size());
  }
  if (solved_frames > 0) {
    *status = P35PStatus::kOk;
    return static_cast<int>(solutions->size());
  }
  // rank(D) <= 1 in every frame: unsolvable (Sec. 4.4).
  *status = any_usable ? P35PStatus::kTemplateFailed : P35PStatus::kDegenerate;
  return 0;
}

}  // namespace p35p
