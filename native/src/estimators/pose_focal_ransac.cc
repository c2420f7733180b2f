#include "p35p/pose_focal_ransac.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <random>
#include <string>

#include <Eigen/Eigenvalues>

#include "estimators/refine_pose_focal.h"
#include "p35p/p35p.h"

namespace p35p {
namespace {

// LO: rounds of (collect inliers, robust LM on them) while the MSAC score
// improves and the inlier set changes. LO uses Cauchy: the inliers of a raw
// minimal model still hold outliers near the threshold. The final refinement
// uses Huber on the points within refinement_error_factor * max_error: least
// squares with bounded influence, which lands closest to the least-squares
// optimum (Cauchy there lost 1-4 points of success on triangulated planes,
// docs/benchmarks.md). Inside RANSAC a loose cost tolerance suffices (LO only
// ranks models); the final refinement converges tighter.
struct RefineStage {
  int rounds;
  int iterations;
  double tolerance;
  RobustLoss loss;
};
constexpr RefineStage kLocalOptimization{3, 10, 1e-6, RobustLoss::kCauchy};
constexpr RefineStage kFinalRefinement{3, 25, 1e-10, RobustLoss::kHuber};
// LM on fewer points is barely over-determined (2 residuals each, 7 unknowns).
constexpr int kMinRefineInliers = 6;
// 3D point sets whose second covariance eigenvalue is below this fraction of
// the first are treated as collinear (std ratio 1e-5): pose is unobservable.
constexpr double kCollinearEigenRatio = 1e-10;
// Coordinates are only known to their rounding error, u * |X| per coordinate:
// far from the origin an exactly collinear set (or a repeated point) has an
// off-line spread of that order, which no ratio to the on-line spread detects.
// Spreads and distances below this many rounding units are treated as zero.
constexpr double kRoundingUnits = 100.0;
// Points closer than this (relative to the RMS scene extent, or the rounding
// floor if larger) count as the same point.
constexpr double kSamePointTolerance = 1e-9;

// Unbiased index in [0, n) from the raw 64-bit stream, so the sequence is the
// same on every standard library (std::uniform_int_distribution is not).
std::size_t uniform_index(std::mt19937_64& rng, std::size_t n) {
  const std::uint64_t range = static_cast<std::uint64_t>(n);
  const std::uint64_t limit =
      std::numeric_limits<std::uint64_t>::max() - std::numeric_limits<std::uint64_t>::max() % range;
  std::uint64_t r;
  do {
    r = rng();
  } while (r >= limit);
  return static_cast<std::size_t>(r % range);
}

// True when the (selected) points leave pose + focal unobservable: fewer than
// 4 distinct points (3 fix only 6 of the 7 unknowns), or all on a line (or one
// point). `noise` is the absolute uncertainty of the coordinates (their rounding
// error); spreads and point distances below kRoundingUnits * noise count as zero.
bool is_degenerate_point_set(const std::vector<Eigen::Vector3d>& X, const std::vector<int>* idx,
                             double noise) {
  const std::size_t n = idx ? idx->size() : X.size();
  if (n < 4) return true;
  const auto at = [&](std::size_t k) -> const Eigen::Vector3d& { return X[idx ? (*idx)[k] : k]; };
  Eigen::Vector3d mean = Eigen::Vector3d::Zero();
  for (std::size_t k = 0; k < n; ++k) mean += at(k);
  mean /= static_cast<double>(n);
  Eigen::Matrix3d C = Eigen::Matrix3d::Zero();
  for (std::size_t k = 0; k < n; ++k) {
    const Eigen::Vector3d d = at(k) - mean;
    C.noalias() += d * d.transpose();
  }
  C /= static_cast<double>(n);
  // The iterative solver: its eigenvalues are accurate to eps * |C| absolutely.
  // computeDirect (closed-form cubic) loses half the digits on the near-double
  // zero eigenvalue of a collinear set (errors ~ sqrt(eps) * |C|, i.e. a
  // "spread" ratio of ~1e-9 from a perfect line).
  Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> eig;
  eig.compute(C, Eigen::EigenvaluesOnly);
  const Eigen::Vector3d ev = eig.eigenvalues();  // ascending: variances along the axes
  const double floor = kRoundingUnits * noise;
  if (!(ev[2] > 0.0) || !(ev[1] > kCollinearEigenRatio * ev[2]) || !(ev[1] > floor * floor))
    return true;
  // At least 4 distinct points: greedy representatives, stop at the 4th.
  const double tol = std::max(kSamePointTolerance * std::sqrt(ev[0] + ev[1] + ev[2]), floor);
  const double tol2 = tol * tol;
  std::array<Eigen::Vector3d, 4> rep;
  int num_rep = 0;
  for (std::size_t k = 0; k < n && num_rep < 4; ++k) {
    bool same = false;
    for (int r = 0; r < num_rep && !same; ++r) same = (at(k) - rep[r]).squaredNorm() <= tol2;
    if (!same) rep[num_rep++] = at(k);
  }
  return num_rep < 4;
}

// Rounding error of the coordinates of X (absolute, same units).
double rounding_noise(const std::vector<Eigen::Vector3d>& X) {
  double m = 0.0;
  for (const auto& P : X) m = std::max(m, P.cwiseAbs().maxCoeff());
  return std::numeric_limits<double>::epsilon() * m;
}

bool is_finite(const CameraPoseFocal& cam) {
  return cam.R.allFinite() && cam.t.allFinite() && std::isfinite(cam.focal);
}

// All work happens in normalised coordinates: image points scaled by 1/s
// (s = mean |x|), world points centred and scaled to unit RMS distance.
class Estimator {
 public:
  Estimator(const std::vector<Eigen::Vector2d>& x, const std::vector<Eigen::Vector3d>& X,
            double tau, double min_focal, double max_focal)
      : x_(x), X_(X), n_(static_cast<int>(x.size())), tau_(tau), tau2_(tau * tau),
        min_focal_(min_focal), max_focal_(max_focal) {
    inliers_.reserve(x.size());
    previous_.reserve(x.size());
  }

  // Squared reprojection error of correspondence i; infinite behind the camera.
  double squared_error(const CameraPoseFocal& cam, int i) const {
    const Eigen::Vector3d p = cam.R * X_[i] + cam.t;
    if (!(p.z() > 0.0)) return std::numeric_limits<double>::infinity();
    const double iz = 1.0 / p.z();
    const double du = cam.focal * p.x() * iz - x_[i].x();
    const double dv = cam.focal * p.y() * iz - x_[i].y();
    return du * du + dv * dv;
  }

  // MSAC score: squared reprojection errors truncated at threshold2 (points
  // behind the camera cost threshold2), counting the points below it. Stops
  // once above `bound`, since such a model cannot become the best; the result
  // then only tells it exceeds the bound.
  double score(const CameraPoseFocal& cam, double threshold2, double bound,
               int* num_inliers) const {
    double s = 0.0;
    int inl = 0;
    for (int i = 0; i < n_; ++i) {
      const double e2 = squared_error(cam, i);
      if (e2 < threshold2) {
        s += e2;
        ++inl;
      } else {
        s += threshold2;
      }
      if (s > bound) break;
    }
    *num_inliers = inl;
    return s;
  }

  void collect_inliers(const CameraPoseFocal& cam, double threshold2, std::vector<int>* idx) const {
    idx->clear();
    for (int i = 0; i < n_; ++i)
      if (squared_error(cam, i) < threshold2) idx->push_back(i);
  }

  bool all_inliers(const CameraPoseFocal& cam, const std::array<int, 4>& sample) const {
    for (int i : sample)
      if (!(squared_error(cam, i) < tau2_)) return false;
    return true;
  }

  bool focal_ok(double f) const { return f >= min_focal_ && f <= max_focal_ && f > 0.0; }

  void set_prior(double prior, double sigma, double residual_scale) {
    refine_.focal_prior = prior;
    refine_.focal_prior_sigma = sigma;
    refine_.prior_residual_scale = residual_scale;
  }

  // Rounds of (collect the points within threshold2, LM with the stage's loss
  // of scale tau on them); a round is kept only if it lowers the MSAC score
  // truncated at threshold2 (`best_score`, with `best_inliers` the points
  // below it), else the loop stops.
  void optimize(const RefineStage& stage, double threshold2, CameraPoseFocal* cam,
                double* best_score, int* best_inliers) {
    refine_.loss = stage.loss;
    refine_.loss_scale = tau_;
    refine_.max_iterations = stage.iterations;
    refine_.function_tolerance = stage.tolerance;
    previous_.clear();
    for (int r = 0; r < stage.rounds; ++r) {
      collect_inliers(*cam, threshold2, &inliers_);
      if (static_cast<int>(inliers_.size()) < kMinRefineInliers) return;
      // Same set as the last round: LM would restart at its own optimum.
      if (inliers_ == previous_) return;
      previous_.swap(inliers_);
      const std::vector<int>& set = previous_;
      CameraPoseFocal trial = *cam;
      if (!refine_pose_focal(x_, X_, &set, refine_, &trial)) return;
      if (!is_finite(trial) || !focal_ok(trial.focal)) return;
      int inl = 0;
      const double s = score(trial, threshold2, std::numeric_limits<double>::infinity(), &inl);
      if (!(s < *best_score)) return;
      *cam = trial;
      *best_score = s;
      *best_inliers = inl;
    }
  }

  double tau2() const { return tau2_; }

 private:
  const std::vector<Eigen::Vector2d>& x_;
  const std::vector<Eigen::Vector3d>& X_;
  const int n_;
  const double tau_, tau2_, min_focal_, max_focal_;
  RefineOptions refine_;
  std::vector<int> inliers_, previous_;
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

// The shortest decimal that reads back as v ("1.5", "1e-13", "inf", "nan").
std::string number_text(double v) {
  char text[32];
  for (int digits = 1; digits <= 17; ++digits) {
    std::snprintf(text, sizeof text, "%.*g", digits, v);
    if (!std::isfinite(v) || std::strtod(text, nullptr) == v) break;
  }
  return text;
}

}  // namespace

std::string check_options(const RansacOptions& o) {
  const auto got = [](double v) { return ", got " + number_text(v); };
  if (!(o.max_error > 0.0) || !std::isfinite(o.max_error))
    return "max_error must be a positive number of pixels" + got(o.max_error);
  if (!(o.confidence > 0.0 && o.confidence < 1.0))
    return "confidence must be in (0, 1)" + got(o.confidence);
  if (o.min_iterations < 0 || o.max_iterations < 1 || o.min_iterations > o.max_iterations)
    return "need 0 <= min_iterations <= max_iterations and max_iterations >= 1, got " +
           std::to_string(o.min_iterations) + ", " + std::to_string(o.max_iterations);
  if (o.min_num_inliers < 4)
    return "min_num_inliers must be >= 4, got " + std::to_string(o.min_num_inliers);
  if (!(o.refinement_error_factor >= 1.0) || !std::isfinite(o.refinement_error_factor))
    return "refinement_error_factor must be >= 1 and finite" + got(o.refinement_error_factor);
  if (!(o.filter_epsilon > 0.0) || !std::isfinite(o.filter_epsilon))
    return "filter_epsilon must be positive and finite" + got(o.filter_epsilon);
  if (!(o.min_focal >= 0.0 && o.min_focal < o.max_focal))
    return "need 0 <= min_focal < max_focal, got [" + number_text(o.min_focal) + ", " +
           number_text(o.max_focal) + "]";
  if (!(o.focal_prior >= 0.0) || !std::isfinite(o.focal_prior))
    return "focal_prior must be >= 0 and finite" + got(o.focal_prior);
  if (!(o.focal_prior_sigma > 0.0) || !std::isfinite(o.focal_prior_sigma))
    return "focal_prior_sigma must be positive and finite" + got(o.focal_prior_sigma);
  return "";
}

bool estimate_pose_focal(const std::vector<Eigen::Vector2d>& x,
                         const std::vector<Eigen::Vector3d>& X, const RansacOptions& options,
                         PoseFocalEstimate* estimate) {
  estimate->num_iterations = 0;
  estimate->num_hypotheses = 0;
  const int n = static_cast<int>(x.size());
  if (n < 4 || X.size() != x.size() || !check_options(options).empty()) return false;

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
  // The normalised points carry the rounding error of the input, scaled by 1/d.
  const double noise = rounding_noise(X);
  if (is_degenerate_point_set(X, nullptr, noise)) return false;

  std::vector<Eigen::Vector2d> xn(n);
  std::vector<Eigen::Vector3d> Xn(n);
  const double inv_s = 1.0 / s, inv_d = 1.0 / d;
  for (int i = 0; i < n; ++i) {
    xn[i] = x[i] * inv_s;
    Xn[i] = (X[i] - c) * inv_d;
  }

  Estimator est(xn, Xn, options.max_error * inv_s, options.min_focal * inv_s,
                options.max_focal * inv_s);
  // The prior term is defined against pixel residuals, which shrink by 1/s here.
  if (options.focal_prior > 0.0)
    est.set_prior(options.focal_prior * inv_s, options.focal_prior_sigma, inv_s);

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
  bool best_refined = false;
  int required = options.max_iterations;
  int hypotheses = 0;
  int iter = 0;
  // Solve with the image axis of larger spread (X for landscape images): it
  // gives usable hypotheses more often than the short one, and trying both
  // halves costs twice the solver time for no better final success
  // (docs/benchmarks.md).
  double spread_x = 0.0, spread_y = 0.0;
  for (const auto& p : xn) {
    spread_x += p.x() * p.x();
    spread_y += p.y() * p.y();
  }
  so.half = spread_y > spread_x ? HalfCoordinate::Y : HalfCoordinate::X;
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
    // A sample made only of inliers of the locally optimised best model would
    // at best reproduce it (LO already fit those points): count it as an
    // iteration but skip the solver, which dominates the run time.
    if (best_refined && est.all_inliers(best, sample)) continue;
    P35PStatus status;
    solve_p35p(xs, Xs, so, &solutions, &status);
    // A sample that does not determine the focal (a plane seen head-on) gives no model.
    if (status != P35PStatus::kOk) continue;
    for (const CameraPoseFocal& sol : solutions) {
      if (!is_finite(sol) || !est.focal_ok(sol.focal)) continue;
      ++hypotheses;
      int inl = 0;
      const double sc = est.score(sol, est.tau2(), best_score, &inl);
      if (!(sc < best_score)) continue;
      best = sol;
      best_score = sc;
      best_inliers = inl;
      best_refined = false;
      if (options.local_optimization && inl >= lo_min_inliers) {
        est.optimize(kLocalOptimization, est.tau2(), &best, &best_score, &best_inliers);
        best_refined = true;
      }
      required = required_iterations(best_inliers, n, options);
    }
  }
  estimate->num_iterations = iter;
  estimate->num_hypotheses = hypotheses;
  if (best_inliers < options.min_num_inliers || best_inliers < 4) return false;

  if (options.final_refinement) {
    const double wide2 =
        options.refinement_error_factor * options.refinement_error_factor * est.tau2();
    int wide_inliers = 0;
    double wide_score =
        est.score(best, wide2, std::numeric_limits<double>::infinity(), &wide_inliers);
    est.optimize(kFinalRefinement, wide2, &best, &wide_score, &wide_inliers);
  }
  std::vector<int> inl;
  est.collect_inliers(best, est.tau2(), &inl);
  if (static_cast<int>(inl.size()) < options.min_num_inliers ||
      is_degenerate_point_set(Xn, &inl, noise / d))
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
