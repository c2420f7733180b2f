#include "estimators/refine_pose_focal.h"

#include <algorithm>
#include <cmath>

#include <Eigen/Cholesky>
#include <Eigen/Geometry>

namespace p35p {
namespace {

// Residual norm (in loss scales) charged to a point behind the camera: large
// enough that LM never prefers pushing inliers behind, finite so costs compare.
constexpr double kBehindResidual = 100.0;
constexpr double kMinDepth = 1e-12;

struct Loss {
  RobustLoss type;
  double c2;      // scale squared
  double inv_c2;  // 1 / scale squared

  explicit Loss(const RefineOptions& o)
      : type(o.loss), c2(o.loss_scale * o.loss_scale), inv_c2(1.0 / c2) {}

  // rho(s) and its derivative w = rho'(s) for s = |r|^2 (IRLS weight).
  double rho(double s) const {
    switch (type) {
      case RobustLoss::kHuber: return s <= c2 ? s : 2.0 * std::sqrt(s * c2) - c2;
      case RobustLoss::kCauchy: return c2 * std::log1p(s * inv_c2);
      case RobustLoss::kTrivial: break;
    }
    return s;
  }
  double weight(double s) const {
    switch (type) {
      case RobustLoss::kHuber: return s <= c2 ? 1.0 : std::sqrt(c2 / s);
      case RobustLoss::kCauchy: return 1.0 / (1.0 + s * inv_c2);
      case RobustLoss::kTrivial: break;
    }
    return 1.0;
  }
};

class Problem {
 public:
  Problem(const std::vector<Eigen::Vector2d>& x, const std::vector<Eigen::Vector3d>& X,
          const std::vector<int>* indices, const RefineOptions& options)
      : x_(x), X_(X), indices_(indices), loss_(options), options_(options),
        behind_cost_(loss_.rho(kBehindResidual * kBehindResidual * loss_.c2)),
        use_prior_(options.focal_prior > 0.0 && options.focal_prior_sigma > 0.0),
        prior_k_(use_prior_ ? options.prior_residual_scale /
                                  (options.focal_prior_sigma * options.focal_prior)
                            : 0.0) {}

  int size() const { return static_cast<int>(indices_ ? indices_->size() : x_.size()); }
  int index(int k) const { return indices_ ? (*indices_)[k] : k; }

  double prior_residual(double f) const { return prior_k_ * (f - options_.focal_prior); }

  double cost(const CameraPoseFocal& cam) const {
    double c = 0.0;
    const int n = size();
    for (int k = 0; k < n; ++k) {
      const int i = index(k);
      const Eigen::Vector3d p = cam.R * X_[i] + cam.t;
      if (!(p.z() > kMinDepth)) {
        c += behind_cost_;
        continue;
      }
      const double iz = 1.0 / p.z();
      const double ru = cam.focal * p.x() * iz - x_[i].x();
      const double rv = cam.focal * p.y() * iz - x_[i].y();
      c += loss_.rho(ru * ru + rv * rv);
    }
    if (use_prior_) {
      const double rp = prior_residual(cam.focal);
      c += rp * rp;
    }
    return c;
  }

  // Gauss-Newton normal equations (upper triangle of H) in the parameters
  // (w, dt, d log f), with IRLS weights from the robust loss.
  void normal_equations(const CameraPoseFocal& cam, Eigen::Matrix<double, 7, 7>* H,
                        Eigen::Matrix<double, 7, 1>* g) const {
    H->setZero();
    g->setZero();
    Eigen::Matrix<double, 7, 1> ju, jv;
    const double f = cam.focal;
    const int n = size();
    for (int k = 0; k < n; ++k) {
      const int i = index(k);
      const Eigen::Vector3d q = cam.R * X_[i];
      const Eigen::Vector3d p = q + cam.t;
      if (!(p.z() > kMinDepth)) continue;
      const double iz = 1.0 / p.z();
      const double u = p.x() * iz, v = p.y() * iz;
      const double ru = f * u - x_[i].x();
      const double rv = f * v - x_[i].y();
      const double w = loss_.weight(ru * ru + rv * rv);
      const double fz = f * iz;
      // d p / d w_k = e_k x q; d r / d p = fz [1 0 -u; 0 1 -v].
      ju << -fz * u * q.y(), fz * (q.z() + u * q.x()), -fz * q.y(), fz, 0.0, -fz * u, f * u;
      jv << -fz * (q.z() + v * q.y()), fz * v * q.x(), fz * q.x(), 0.0, fz, -fz * v, f * v;
      for (int a = 0; a < 7; ++a) {
        const double wa = w * ju[a], wb = w * jv[a];
        for (int b = a; b < 7; ++b) (*H)(a, b) += wa * ju[b] + wb * jv[b];
        (*g)[a] += wa * ru + wb * rv;
      }
    }
    if (use_prior_) {
      const double jp = prior_k_ * f;
      (*H)(6, 6) += jp * jp;
      (*g)[6] += jp * prior_residual(f);
    }
  }

 private:
  const std::vector<Eigen::Vector2d>& x_;
  const std::vector<Eigen::Vector3d>& X_;
  const std::vector<int>* indices_;
  const Loss loss_;
  const RefineOptions& options_;
  const double behind_cost_;
  const bool use_prior_;
  const double prior_k_;
};

CameraPoseFocal apply_step(const CameraPoseFocal& cam, const Eigen::Matrix<double, 7, 1>& d) {
  CameraPoseFocal out = cam;
  const Eigen::Vector3d w = d.head<3>();
  const double theta = w.norm();
  if (theta > 0.0) out.R = Eigen::AngleAxisd(theta, w / theta).toRotationMatrix() * cam.R;
  out.t = cam.t + d.segment<3>(3);
  out.focal = cam.focal * std::exp(d[6]);
  return out;
}

}  // namespace

bool refine_pose_focal(const std::vector<Eigen::Vector2d>& x, const std::vector<Eigen::Vector3d>& X,
                       const std::vector<int>* indices, const RefineOptions& options,
                       CameraPoseFocal* camera, RefineSummary* summary) {
  if (!(options.loss_scale > 0.0) || !(camera->focal > 0.0)) return false;
  const Problem problem(x, X, indices, options);
  if (problem.size() == 0) return false;

  CameraPoseFocal cam = *camera;
  double cost = problem.cost(cam);
  if (summary) {
    summary->initial_cost = cost;
    summary->final_cost = cost;
    summary->iterations = 0;
  }
  if (!std::isfinite(cost)) return false;

  Eigen::Matrix<double, 7, 7> H;
  Eigen::Matrix<double, 7, 1> g;
  double lambda = 1e-4;
  bool rebuild = true;
  int it = 0;
  for (; it < options.max_iterations; ++it) {
    if (rebuild) {
      problem.normal_equations(cam, &H, &g);
      if (g.lpNorm<Eigen::Infinity>() <= 1e-14 * (1.0 + cost)) break;
      rebuild = false;
    }
    // Marquardt damping on the diagonal, floored so unobserved directions
    // (e.g. all points behind) stay solvable.
    Eigen::Matrix<double, 7, 7> A = H;
    for (int a = 0; a < 7; ++a) A(a, a) += lambda * std::max(H(a, a), 1e-12);
    const Eigen::Matrix<double, 7, 1> step = -A.selfadjointView<Eigen::Upper>().ldlt().solve(g);
    if (!step.allFinite()) break;
    // Decrease the Gauss-Newton model predicts (cost = sum rho, gradient 2 g,
    // Hessian ~ 2 H); when even that is negligible we are at the optimum, and
    // trying steps would only inflate lambda on rounding noise.
    const double predicted =
        -(2.0 * g.dot(step) + step.dot(H.selfadjointView<Eigen::Upper>() * step));
    if (!(predicted > options.function_tolerance * cost)) break;
    const CameraPoseFocal trial = apply_step(cam, step);
    const double trial_cost = problem.cost(trial);
    if (std::isfinite(trial_cost) && trial_cost < cost) {
      const double decrease = cost - trial_cost;
      cam = trial;
      cost = trial_cost;
      rebuild = true;
      lambda = std::max(lambda * 0.1, 1e-12);
      if (decrease <= options.function_tolerance * cost ||
          step.norm() <= options.step_tolerance * (1.0 + cam.t.norm())) {
        ++it;
        break;
      }
    } else {
      lambda *= 10.0;
      if (lambda > 1e12) break;
    }
  }
  *camera = cam;
  if (summary) {
    summary->final_cost = cost;
    summary->iterations = it;
  }
  return true;
}

}  // namespace p35p
