#include "p35p/pose_focal_ransac.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdlib>
#include <limits>
#include <random>

#include <Eigen/Eigenvalues>

#include "estimators/refine_pose_focal.h"
#include "p35p/p35p.h"

namespace p35p {
namespace {

// LO: rounds of (collect inliers, robust LM on them) while the MSAC score improves.
constexpr int kLoRounds = 3;
constexpr int kLoIterations = 10;
constexpr int kFinalRounds = 3;
constexpr int kFinalIterations = 25;
// LM on fewer points is barely over-determined (2 residuals each, 7 unknowns).
constexpr int kMinRefineInliers = 6;
// 3D point sets whose second covariance eigenvalue is below this fraction of
// the first are treated as collinear (std ratio 1e-5): pose is unobservable.
constexpr double kCollinearEigenRatio = 1e-10;

// Development switch for the half-coordinate experiment: 0 = X, 1 = X then Y,
// 2 = alternate per sample. Read from P35P_HALF_MODE.
int half_mode() {
  static const int mode = [] {
    const char* s = std::getenv("P35P_HALF_MODE");
    return s ? std::atoi(s) : 0;
  }();
  return mode;
}

RobustLoss dev_loss(const char* var) {
  const char* s = std::getenv(var);
  const int v = s ? std::atoi(s) : 2;
  return v == 0 ? RobustLoss::kTrivial : v == 1 ? RobustLoss::kHuber : RobustLoss::kCauchy;
}

// Unbiased index in [0, n) from the raw 64-bit stream, so the sequence is the
// same on every standard library (std::uniform_int_distribution is not).
std::size_t uniform_index(std::mt19937_64& rng, std::size_t n) {
  const std::uint64_t range = static_cast<std::uint64_t>(n);
  const std::uint64_t limit = std::numeric_limits<std::uint64_t>::max() -
                              std::numeric_limits<std::uint64_t>::max() % range;
  std::uint64_t r;
  do {
    r = rng();
  } while (r >= limit);
  return static_cast<std::size_t>(r % range);
}

bool is_collinear_or_point(const std::vector<Eigen::Vector3d>& X, const std::vector<int>* idx) {
  const std::size_t n = idx ? idx->size() : X.size();
  if (n < 3) return true;
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (std::size_t k = 0; k < n; ++k) mean += X[idx ? (*idx)[k] : k];
  mean /= static_cast<double>(n);
  Eigen::Matrix3d C = Eigen::Matrix3d::Zero();
  for (std::size_t k = 0; k < n; ++k) {
    const Eigen::Vector3d d = X[idx ? (*idx)[k] : k] - mean;
    C.noalias() += d * d.transpose();
  }
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig;
  eig.computeDirect(C, Eigen::EigenvaluesOnly);
  const Eigen::Vector3d ev = eig.eigenvalues();  // ascending
  return !(ev[2] > 0.0) || !(ev[1] > kCollinearEigenRatio * ev[2]);
}

bool is_finite(const CameraPoseFocal& cam) {
  return cam.R.allFinite() && cam.t.allFinite() && std::isfinite(cam.focal);
}

// All work happens in normalised coordinates: image points scaled by 1/s
// (s = mean |x|), world points centred and scaled to unit RMS distance.
class Estimator {
 public:
  Estimator(const std::vector<Eigen::Vector2d>& x, const std::vector<Eigen::Vector3d>& X,
            const RansacOptions& options, double tau, double min_focal, double max_focal)
      : x_(x), X_(X), options_(options), n_(static_cast<int>(x.size())),
        tau_(tau), tau2_(tau * tau), min_focal_(min_focal), max_focal_(max_focal) {
    inliers_.reserve(x.size());
  }

  // MSAC score: sum of squared reprojection errors truncated at tau^2, points
  // behind the camera charged tau^2. Stops once above `bound` (the result is
  // then only known to exceed it).
  double score(const CameraPoseFocal& cam, double bound, int* num_inliers) const {
    double s = 0.0;
    int inl = 0;
    for (int i = 0; i < n_; ++i) {
      const Eigen::Vector3d p = cam.R * X_[i] + cam.t;
      double e2 = tau2_;
      if (p.z() > 0.0) {
        const double iz = 1.0 / p.z();
        const double du = cam.focal * p.x() * iz - x_[i].x();
        const double dv = cam.focal * p.y() * iz - x_[i].y();
        const double d2 = du * du + dv * dv;
        if (d2 < tau2_) {
          e2 = d2;
          ++inl;
        }
      }
      s += e2;
      if (s > bound) break;
    }
    *num_inliers = inl;
    return s;
  }

  void collect_inliers(const CameraPoseFocal& cam, std::vector<int>* idx) const {
    idx->clear();
    for (int i = 0; i < n_; ++i) {
      const Eigen::Vector3d p = cam.R * X_[i] + cam.t;
      if (!(p.z() > 0.0)) continue;
      const double iz = 1.0 / p.z();
      const double du = cam.focal * p.x() * iz - x_[i].x();
      const double dv = cam.focal * p.y() * iz - x_[i].y();
      if (du * du + dv * dv < tau2_) idx->push_back(i);
    }
  }

  bool focal_ok(double f) const { return f >= min_focal_ && f <= max_focal_ && f > 0.0; }

  // Repeated robust refinement on the current inliers; keeps each round only
  // if the MSAC score improves.
  void optimize(int rounds, int iterations, RobustLoss loss, CameraPoseFocal* cam, double* best_score,
                int* best_inliers) {
    RefineOptions ro;
    ro.loss = loss;
    ro.loss_scale = tau_;
    ro.max_iterations = iterations;
    ro.focal_prior = prior_;
    ro.focal_prior_sigma = options_.focal_prior_sigma;
    ro.prior_residual_scale = prior_residual_scale_;
    for (int r = 0; r < rounds; ++r) {
      collect_inliers(*cam, &inliers_);
      if (static_cast<int>(inliers_.size()) < kMinRefineInliers) return;
      CameraPoseFocal trial = *cam;
      if (!refine_pose_focal(x_, X_, &inliers_, ro, &trial)) return;
      if (!is_finite(trial) || !focal_ok(trial.focal)) return;
      int inl = 0;
      const double s = score(trial, std::numeric_limits<double>::infinity(), &inl);
      if (!(s < *best_score)) return;
      *cam = trial;
      *best_score = s;
      *best_inliers = inl;
    }
  }

  void set_prior(double prior, double residual_scale) {
    prior_ = prior;
    prior_residual_scale_ = residual_scale;
  }

 private:
  const std::vector<Eigen::Vector2d>& x_;
  const std::vector<Eigen::Vector3d>& X_;
  const RansacOptions& options_;
  const int n_;
  const double tau_, tau2_, min_focal_, max_focal_;
  double prior_ = 0.0, prior_residual_scale_ = 1.0;
  std::vector<int> inliers_;
};

// Samples needed so that an all-inlier 4-sample is drawn with `confidence`.
int required_iterations(int num_inliers, int n, const RansacOptions& o) {
  const double w = static_cast<double>(num_inliers) / n;
  const double p = w * w * w * w;
  if (p >= 1.0) return 0;
  if (!(p > 0.0) || !(o.confidence < 1.0)) return o.max_iterations;
  const double k = std::log(1.0 - std::max(o.confidence, 0.0)) / std::log1p(-p);
  if (!(k < o.max_iterations)) return o.max_iterations;
  return static_cast<int>(std::ceil(k));
}

}  // namespace

bool estimate_pose_focal(const std::vector<Eigen::Vector2d>& x,
                         const std::vector<Eigen::Vector3d>& X,
                         const RansacOptions& options,
                         PoseFocalEstimate* estimate) {
  estimate->num_iterations = 0;
  estimate->num_hypotheses = 0;
  const int n = static_cast<int>(x.size());
  if (n < 4 || X.size() != x.size() || !(options.max_error > 0.0)) return false;

  // Normalisation: xn = x / s; Xn = (X - c) / d. A camera (R, tn, fn) in these
  // units maps back to R, t = d tn - R c, f = s fn.
  double s = 0.0;
  for (const auto& p : x) s += p.norm();
  s /= n;
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (const auto& P : X) c += P;
  c /= n;
  double d2 = 0.0;
  for (const auto& P : X) d2 += (P - c).squaredNorm();
  const double d = std::sqrt(d2 / n);
  if (!(s > 0.0) || !std::isfinite(s) || !(d > 1e-12 * std::max(1.0, c.norm())) ||
      !std::isfinite(d))
    return false;
  if (is_collinear_or_point(X, nullptr)) return false;

  std::vector<Eigen::Vector2d> xn(n);
  std::vector<Eigen::Vector3d> Xn(n);
  const double inv_s = 1.0 / s, inv_d = 1.0 / d;
  for (int i = 0; i < n; ++i) {
    xn[i] = x[i] * inv_s;
    Xn[i] = (X[i] - c) * inv_d;
  }

  Estimator est(xn, Xn, options, options.max_error * inv_s, options.min_focal * inv_s,
                options.max_focal * inv_s);
  // The prior cost is defined in pixel units; residuals shrink by 1/s here.
  if (options.focal_prior > 0.0) est.set_prior(options.focal_prior * inv_s, inv_s);

  std::mt19937_64 rng(options.seed);
  P35POptions so;
  so.filter = true;
  so.epsilon = options.filter_epsilon;
  std::vector<CameraPoseFocal> solutions;
  solutions.reserve(10);
  std::array<int, 4> sample;
  std::array<Eigen::Vector2d, 4> xs;
  std::array<Eigen::Vector3d, 4> Xs;
  const int lo_min_inliers = std::max(options.min_num_inliers, kMinRefineInliers);

  CameraPoseFocal best;
  double best_score = std::numeric_limits<double>::infinity();
  int best_inliers = 0;
  int required = options.max_iterations;
  int hypotheses = 0;
  int iter = 0;
  const int mode = half_mode();
  for (; iter < options.max_iterations; ++iter) {
    if (iter >= options.min_iterations && iter >= required) break;
    for (int k = 0; k < 4; ++k) {
      int idx;
      bool dup;
      do {
        idx = static_cast<int>(uniform_index(rng, n));
        dup = false;
        for (int j = 0; j < k; ++j) dup |= sample[j] == idx;
      } while (dup);
      sample[k] = idx;
      xs[k] = xn[idx];
      Xs[k] = Xn[idx];
    }
    const int num_halves = mode == 1 ? 2 : 1;
    for (int h = 0; h < num_halves; ++h) {
      so.half = (mode == 1 ? h == 1 : mode == 2 && (iter & 1)) ? HalfCoordinate::Y
                                                              : HalfCoordinate::X;
      solve_p35p(xs, Xs, so, &solutions);
      for (const CameraPoseFocal& sol : solutions) {
        if (!is_finite(sol) || !est.focal_ok(sol.focal)) continue;
        ++hypotheses;
        int inl = 0;
        const double sc = est.score(sol, best_score, &inl);
        if (!(sc < best_score)) continue;
        best = sol;
        best_score = sc;
        best_inliers = inl;
        if (options.local_optimization && inl >= lo_min_inliers)
          est.optimize(kLoRounds, kLoIterations, dev_loss("P35P_LO_LOSS"), &best, &best_score, &best_inliers);
        required = required_iterations(best_inliers, n, options);
      }
    }
  }
  estimate->num_iterations = iter;
  estimate->num_hypotheses = hypotheses;
  if (best_inliers < options.min_num_inliers || best_inliers < 4) return false;

  if (options.final_refinement)
    est.optimize(kFinalRounds, kFinalIterations, dev_loss("P35P_FINAL_LOSS"), &best, &best_score, &best_inliers);
  std::vector<int> inl;
  est.collect_inliers(best, &inl);
  if (static_cast<int>(inl.size()) < options.min_num_inliers || is_collinear_or_point(Xn, &inl))
    return false;

  CameraPoseFocal out;
  out.R = best.R;
  out.t = d * best.t - best.R * c;
  out.focal = s * best.focal;
  out.residual = 0.0;
  if (!is_finite(out)) return false;
  estimate->camera = out;
  estimate->inlier_mask.assign(n, 0);
  for (int i : inl) estimate->inlier_mask[i] = 1;
  estimate->num_inliers = static_cast<int>(inl.size());
  return true;
}

}  // namespace p35p
