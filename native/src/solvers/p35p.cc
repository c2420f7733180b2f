// P3.5P minimal solver (Wu, CVPR 2015), following the outline of Table 2.
#include "p35p/p35p.h"

#include <algorithm>
#include <cmath>
#include <complex>

#include <Eigen/Dense>
#include <Eigen/Eigenvalues>

#include "solvers/p35p_template.generated.h"

namespace p35p {

const char* to_string(P35PStatus status) {
  switch (status) {
    case P35PStatus::kOk: return "ok";
    case P35PStatus::kNonFinite: return "non-finite input";
    case P35PStatus::kDegenerate: return "degenerate configuration";
    case P35PStatus::kTemplateFailed: return "elimination template rank-deficient";
  }
  return "unknown";
}

namespace {

using Matrix10 = Eigen::Matrix<double, 10, 10>;
using Matrix20 = Eigen::Matrix<double, 20, 20>;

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

// Below this ratio of singular values of the row-normalised D, the
// parametrisation is (close to) degenerate: some solution has a rotation
// quaternion [0, *, *, 0], i.e. qx, qy at infinity (Sec. 4.4).
constexpr double kDegenerateRatio = 1e-3;
// Below this ratio, rank(D) <= 1: no auxiliary rotation helps (Sec. 4.4).
constexpr double kRankOneRatio = 1e-10;
// Relative pivot size below which the template is treated as rank deficient.
constexpr double kPivotRatio = 1e-13;
// Eigenvalues with |imag| below this (relative) are taken as real roots: a
// pair of nearly equal real roots can come out as a complex pair.
constexpr double kImagTolerance = 1e-6;
// Working-frame focal lengths below this are the trivial (f = 0) solutions of
// coplanar points (Sec. 3.3); image coordinates are normalised to O(1).
constexpr double kMinFocal = 1e-8;

// Singular value ratios sigma_3 / sigma_1 and sigma_2 / sigma_1 of D with its
// rows scaled to unit length.
void degeneracy_ratios(const Problem& p, double* ratio3, double* ratio2) {
  double d[4][3];
  generated::compute_degeneracy_matrix(p.x, p.y, p.X, d);
  Eigen::Matrix<double, 4, 3> D;
  for (int r = 0; r < 4; ++r) {
    const Eigen::Vector3d row(d[r][0], d[r][1], d[r][2]);
    const double n = row.norm();
    D.row(r) = n > 0.0 ? Eigen::RowVector3d(row.transpose() / n) : Eigen::RowVector3d::Zero();
  }
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> es;
  es.computeDirect(D.transpose() * D, Eigen::EigenvaluesOnly);
  const Eigen::Vector3d ev = es.eigenvalues().cwiseMax(0.0);  // ascending
  if (!(ev(2) > 0.0)) {
    *ratio3 = *ratio2 = 0.0;
    return;
  }
  *ratio3 = std::sqrt(ev(0) / ev(2));
  *ratio2 = std::sqrt(ev(1) / ev(2));
}

// F(qx, qy), 4x3, from the structured row parameters.
Eigen::Matrix<double, 4, 3> evaluate_f(const double fp[4][generated::kRowParams], double qx,
                                       double qy) {
  const double d = qx * qx - qy * qy, m = qx * qy, c = 1.0 - qx * qx - qy * qy;
  Eigen::Matrix<double, 4, 3> F;
  for (int r = 0; r < 4; ++r) {
    const double* p = fp[r];
    F(r, 0) = p[0] + p[1] * qx + p[2] * qy + p[3] * d + p[4] * m;
    F(r, 1) = p[5] + p[6] * qx + p[7] * qy + p[8] * d + p[9] * m;
    F(r, 2) = p[10] * qx + p[11] * qy + p[12] * c;
  }
  return F;
}

// Null vector of a rank-2 4x3 matrix: the largest cross product of two rows.
Eigen::Vector3d null_vector(const Eigen::Matrix<double, 4, 3>& F) {
  Eigen::Vector3d best = Eigen::Vector3d::Zero();
  double best_norm = -1.0;
  for (int a = 0; a < 4; ++a) {
    for (int b = a + 1; b < 4; ++b) {
      const Eigen::Vector3d n = F.row(a).transpose().cross(F.row(b).transpose());
      const double nn = n.squaredNorm();
      if (nn > best_norm) {
        best_norm = nn;
        best = n;
      }
    }
  }
  return best;
}

// Pose and focal from (qx, qy): [fc, fs, 1] spans the null space of F
// (Sec. 4.3), then t by least squares on the 7 image coordinate constraints.
bool recover_camera(const Problem& p, const double fp[4][generated::kRowParams], double qx,
                    double qy, Candidate* out) {
  const Eigen::Vector3d n = null_vector(evaluate_f(fp, qx, qy));
  if (!(std::abs(n(2)) > 0.0)) return false;
  const double fc = n(0) / n(2), fs = n(1) / n(2);
  const double focal = std::hypot(fc, fs);
  if (!(focal > kMinFocal) || !std::isfinite(focal)) return false;

  const double s = 1.0 + qx * qx + qy * qy;
  Eigen::Matrix3d R_rho;
  R_rho << 1 + qx * qx - qy * qy, 2 * qx * qy, 2 * qy,
           2 * qx * qy, 1 - qx * qx + qy * qy, -2 * qx,
           -2 * qy, 2 * qx, 1 - qx * qx - qy * qy;
  R_rho /= s;
  const double c = fc / focal, sn = fs / focal;
  Eigen::Matrix3d R_theta;
  R_theta << c, -sn, 0, sn, c, 0, 0, 0, 1;
  const Eigen::Matrix3d R = R_theta * R_rho;

  // focal * (R X + t)_x = x (R X + t)_z, and likewise for y: linear in t.
  Eigen::Matrix3d AtA = Eigen::Matrix3d::Zero();
  Eigen::Vector3d Atb = Eigen::Vector3d::Zero();
  auto add = [&](const Eigen::Vector3d& a, double b) {
    AtA.noalias() += a * a.transpose();
    Atb += a * b;
  };
  for (int i = 0; i < 4; ++i) {
    const Eigen::Vector3d RX = R * Eigen::Vector3d(p.X[i][0], p.X[i][1], p.X[i][2]);
    add(Eigen::Vector3d(focal, 0.0, -p.x[i]), p.x[i] * RX(2) - focal * RX(0));
    if (i < 3) add(Eigen::Vector3d(0.0, focal, -p.y[i]), p.y[i] * RX(2) - focal * RX(1));
  }
  const Eigen::Vector3d t = AtA.ldlt().solve(Atb);
  if (!t.allFinite()) return false;
  out->R = R;
  out->t = t;
  out->focal = focal;
  return true;
}

// Gauss-Newton step on the four minors (overdetermined in qx, qy): sharpens
// roots read from the eigen decomposition.
void polish_root(const double minors[4][28], double* qx, double* qy) {
  double pw_x[7], pw_y[7];
  pw_x[0] = pw_y[0] = 1.0;
  for (int e = 1; e < 7; ++e) {
    pw_x[e] = pw_x[e - 1] * *qx;
    pw_y[e] = pw_y[e - 1] * *qy;
  }
  Eigen::Matrix<double, 4, 2> J = Eigen::Matrix<double, 4, 2>::Zero();
  Eigen::Vector4d r = Eigen::Vector4d::Zero();
  for (int d = 0, idx = 0; d <= 6; ++d) {
    for (int b = 0; b <= d; ++b, ++idx) {
      const int a = d - b;
      const double v = pw_x[a] * pw_y[b];
      const double dx = a > 0 ? a * pw_x[a - 1] * pw_y[b] : 0.0;
      const double dy = b > 0 ? b * pw_x[a] * pw_y[b - 1] : 0.0;
      for (int k = 0; k < 4; ++k) {
        r(k) += minors[k][idx] * v;
        J(k, 0) += minors[k][idx] * dx;
        J(k, 1) += minors[k][idx] * dy;
      }
    }
  }
  const Eigen::Matrix2d JtJ = J.transpose() * J;
  const double det = JtJ.determinant();
  if (!(std::abs(det) > 1e-300)) return;
  const Eigen::Vector2d step = JtJ.inverse() * (J.transpose() * r);
  if (!step.allFinite()) return;
  *qx -= step(0);
  *qy -= step(1);
}

enum class AttemptResult { kSolved, kRankDeficient };

// Steps 2-5 of Table 2 on one working-frame problem.
template <class Sink>
AttemptResult solve_working_frame(const Problem& p, Sink&& sink) {
  double fp[4][generated::kRowParams];
  generated::compute_f_params(p.x, p.y, p.X, fp);
  double minors[4][28];
  generated::compute_minors(fp, minors);
  for (auto& m : minors) {
    double scale = 0.0;
    for (double c : m) scale = std::max(scale, std::abs(c));
    if (!(scale > 0.0) || !std::isfinite(scale)) return AttemptResult::kRankDeficient;
    for (double& c : m) c /= scale;
  }

  Eigen::Matrix<double, 20, 30> T;
  generated::fill_template(minors, T);
  const Eigen::PartialPivLU<Matrix20> lu(T.leftCols<20>());
  const auto diag = lu.matrixLU().diagonal().cwiseAbs();
  if (!(diag.minCoeff() > kPivotRatio * diag.maxCoeff())) return AttemptResult::kRankDeficient;
  const Eigen::Matrix<double, 20, 10> Y = lu.solve(T.rightCols<10>());
  Matrix10 A;
  generated::fill_action_matrix(Y, A);
  if (!A.allFinite()) return AttemptResult::kRankDeficient;

  const Eigen::EigenSolver<Matrix10> es(A, true);
  if (es.info() != Eigen::Success) return AttemptResult::kRankDeficient;
  const auto& values = es.eigenvalues();
  const auto& vectors = es.eigenvectors();
  for (int i = 0; i < 10; ++i) {
    const std::complex<double> lambda = values(i);
    if (std::abs(lambda.imag()) > kImagTolerance * (1.0 + std::abs(lambda.real()))) continue;
    // Complex pairs from nearly double real roots: the positive-imaginary one
    // stands for both; polishing may still separate them.
    if (lambda.imag() < 0.0) continue;
    std::complex<double> num = 0.0;
    double den = 0.0;
    for (const auto& pr : generated::kQyPairs) {
      num += vectors(pr[0], i) * std::conj(vectors(pr[1], i));
      den += std::norm(vectors(pr[1], i));
    }
    if (!(den > 0.0)) continue;
    double qx = lambda.real(), qy = (num / den).real();
    polish_root(minors, &qx, &qy);
    Candidate c;
    if (recover_camera(p, fp, qx, qy, &c)) sink(c);
  }
  return AttemptResult::kSolved;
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

  // Auxiliary world rotations (Sec. 4.4), tried in turn when D says the
  // current frame is degenerate or the template turns out rank deficient.
  static const Eigen::Matrix3d kAux[] = {
      Eigen::Matrix3d::Identity(),
      axis_rotation(0, M_PI / 2),
      axis_rotation(1, M_PI / 2),
      axis_rotation(2, 0.7) * axis_rotation(0, 1.1),
  };
  bool any_rank_two = false;
  for (const Eigen::Matrix3d& aux : kAux) {
    Problem p = base;
    for (int i = 0; i < 4; ++i) {
      const Eigen::Vector3d Xr = aux * Xn[i];
      for (int c = 0; c < 3; ++c) p.X[i][c] = Xr(c);
    }
    double ratio3, ratio2;
    degeneracy_ratios(p, &ratio3, &ratio2);
    if (ratio2 < kRankOneRatio) {
      if (&aux == &kAux[0]) break;  // rank(D) <= 1 does not depend on the frame
      continue;
    }
    any_rank_two = true;
    if (ratio3 < kDegenerateRatio) continue;

    // Working frame -> input frame: R = S R' aux Z, t = world_scale S t' - R c.
    const Eigen::Matrix3d to_input = aux * Z;
    const AttemptResult result = solve_working_frame(p, [&](const Candidate& c) {
      CameraPoseFocal cam;
      cam.R = S * c.R * to_input;
      cam.t = world_scale * (S * c.t) - cam.R * centroid;
      cam.focal = c.focal * image_scale;
      // Filtering coordinate of the 4th point, in the input frame.
      const Eigen::Vector3d Y4 = cam.R * X[3] + cam.t;
      const int fcoord = half_y ? 0 : 1;
      cam.residual = std::abs(cam.focal * Y4(fcoord) / Y4(2) - x[3](fcoord));
      if (!cam.R.allFinite() || !cam.t.allFinite() || !std::isfinite(cam.focal) ||
          !std::isfinite(cam.residual)) {
        return;
      }
      if (options.filter) {
        if (!(cam.residual <= options.epsilon * cam.focal)) return;
        for (int i = 0; i < 4; ++i) {
          if (!((cam.R * X[i] + cam.t)(2) > 0.0)) return;
        }
      }
      solutions->push_back(cam);
    });
    if (result == AttemptResult::kSolved) {
      *status = P35PStatus::kOk;
      return static_cast<int>(solutions->size());
    }
  }
  *status = any_rank_two ? P35PStatus::kTemplateFailed : P35PStatus::kDegenerate;
  return 0;
}

}  // namespace p35p
