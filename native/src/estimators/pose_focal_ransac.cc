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

// ---- Normalisation -----------------------------------------------------------
// All estimation happens in normalised coordinates: xn = x / s (s = mean |x|),
// Xn = (X - c) / d (d = RMS distance to the centroid c). A camera (R, tn, fn)
// in these units is R, t = d tn - R c, f = s fn in the caller's.
struct Normalization {
  double image_scale = 1.0;      // s, pixels
  double inv_image_scale = 1.0;  // 1 / s: thresholds and focal bounds scale by it
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();  // c
  double world_scale = 1.0;                            // d
};

// False when either scale vanishes or is not finite (all image points at the
// principal point, all world points at one place).
bool find_normalization(const std::vector<Eigen::Vector2d>& x,
                        const std::vector<Eigen::Vector3d>& X, Normalization* norm) {
  const int n = static_cast<int>(x.size());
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
  norm->image_scale = s;
  norm->inv_image_scale = 1.0 / s;
  norm->centroid = c;
  norm->world_scale = d;
  return true;
}

void normalize_points(const std::vector<Eigen::Vector2d>& x, const std::vector<Eigen::Vector3d>& X,
                      const Normalization& norm, std::vector<Eigen::Vector2d>* xn,
                      std::vector<Eigen::Vector3d>* Xn) {
  const std::size_t n = x.size();
  const double inv_d = 1.0 / norm.world_scale;
  xn->resize(n);
  Xn->resize(n);
  for (std::size_t i = 0; i < n; ++i) {
    (*xn)[i] = x[i] * norm.inv_image_scale;
    (*Xn)[i] = (X[i] - norm.centroid) * inv_d;
  }
}

// A camera found in normalised coordinates, in the caller's.
CameraPoseFocal to_input_frame(const CameraPoseFocal& camera, const Normalization& norm) {
  CameraPoseFocal out;
  out.R = camera.R;
  out.t = norm.world_scale * camera.t - camera.R * norm.centroid;
  out.focal = norm.image_scale * camera.focal;
  out.residual = 0.0;
  return out;
}

// Solve with the image axis of larger spread (X for landscape images): it
// gives usable hypotheses more often than the short one, and trying both
// halves costs twice the solver time for no better final success
// (docs/benchmarks.md).
HalfCoordinate axis_of_larger_spread(const std::vector<Eigen::Vector2d>& xn) {
  double spread_x = 0.0, spread_y = 0.0;
  for (const auto& p : xn) {
    spread_x += p.x() * p.x();
    spread_y += p.y() * p.y();
  }
  return spread_y > spread_x ? HalfCoordinate::Y : HalfCoordinate::X;
}

// ---- The estimator: generate, score, refine ----------------------------------

// A model with its MSAC score at some threshold and the number of points below it.
struct ScoredModel {
  CameraPoseFocal camera;
  double score = std::numeric_limits<double>::infinity();
  int num_inliers = 0;
};

// Pose + focal from 2D-3D points, in PoseLib's shape: generate_models solves a
// minimal sample, score_model is MSAC, refine_model is LO (and the final
// refinement). Works on the normalised points; the RANSAC loop (run_lo_ransac)
// only drives it.
class PoseFocalEstimator {
 public:
  PoseFocalEstimator(const std::vector<Eigen::Vector2d>& xn, const std::vector<Eigen::Vector3d>& Xn,
                     const RansacOptions& options, double inv_image_scale)
      : x_(xn), X_(Xn), n_(static_cast<int>(xn.size())), tau_(options.max_error * inv_image_scale),
        tau2_(tau_ * tau_), min_focal_(options.min_focal * inv_image_scale),
        max_focal_(options.max_focal * inv_image_scale) {
    solver_.filter = true;
    solver_.epsilon = options.filter_epsilon;
    solver_.half = axis_of_larger_spread(xn);
    // The prior term is defined against pixel residuals, which shrink by 1/s here.
    if (options.focal_prior > 0.0) {
      refine_.focal_prior = options.focal_prior * inv_image_scale;
      refine_.focal_prior_sigma = options.focal_prior_sigma;
      refine_.prior_residual_scale = inv_image_scale;
    }
    inliers_.reserve(xn.size());
    previous_.reserve(xn.size());
  }

  int num_points() const { return n_; }
  // The squared inlier threshold, normalised units.
  double tau2() const { return tau2_; }

  // The P3.5P models of a minimal sample; false when the sample gives none (a
  // plane seen head-on does not determine the focal).
  bool generate_models(const std::array<int, 4>& sample, std::vector<CameraPoseFocal>* models) {
    for (int k = 0; k < 4; ++k) {
      sample_x_[k] = x_[sample[k]];
      sample_X_[k] = X_[sample[k]];
    }
    P35PStatus status;
    solve_p35p(sample_x_, sample_X_, solver_, models, &status);
    return status == P35PStatus::kOk;
  }

  // Finite, with the focal within the bounds: worth scoring.
  bool is_plausible(const CameraPoseFocal& cam) const {
    const double f = cam.focal;
    return is_finite(cam) && f >= min_focal_ && f <= max_focal_ && f > 0.0;
  }

  // MSAC score: squared reprojection errors truncated at threshold2 (points
  // behind the camera cost threshold2), counting the points below it. Stops
  // once above `bound`, since such a model cannot become the best; the result
  // then only tells it exceeds the bound.
  double score_model(const CameraPoseFocal& cam, double threshold2, double bound,
                     int* num_inliers) const {
    double cost = 0.0;
    int count = 0;
    for (int i = 0; i < n_; ++i) {
      const double e2 = squared_error(cam, i);
      if (e2 < threshold2) {
        cost += e2;
        ++count;
      } else {
        cost += threshold2;
      }
      if (cost > bound) break;
    }
    *num_inliers = count;
    return cost;
  }

  void collect_inliers(const CameraPoseFocal& cam, double threshold2, std::vector<int>* idx) const {
    idx->clear();
    for (int i = 0; i < n_; ++i)
      if (squared_error(cam, i) < threshold2) idx->push_back(i);
  }

  // True when every point of the sample is an inlier (within tau) of cam.
  bool fits_all(const CameraPoseFocal& cam, const std::array<int, 4>& sample) const {
    for (int i : sample)
      if (!(squared_error(cam, i) < tau2_)) return false;
    return true;
  }

  // Rounds of (collect the points within threshold2, LM with the stage's loss
  // of scale tau on them); a round is kept only if it lowers model->score (the
  // MSAC score truncated at threshold2), else the loop stops.
  void refine_model(const RefineStage& stage, double threshold2, ScoredModel* model) {
    configure_refinement(stage);
    previous_.clear();
    for (int r = 0; r < stage.rounds; ++r) {
      collect_inliers(model->camera, threshold2, &inliers_);
      if (static_cast<int>(inliers_.size()) < kMinRefineInliers) return;
      // Same set as the last round: LM would restart at its own optimum.
      if (inliers_ == previous_) return;
      previous_.swap(inliers_);
      CameraPoseFocal trial = model->camera;
      if (!refine_pose_focal(x_, X_, &previous_, refine_, &trial)) return;
      if (!is_plausible(trial)) return;
      int count = 0;
      const double score =
          score_model(trial, threshold2, std::numeric_limits<double>::infinity(), &count);
      if (!(score < model->score)) return;
      model->camera = trial;
      model->score = score;
      model->num_inliers = count;
    }
  }

 private:
  // Squared reprojection error of correspondence i; infinite behind the camera.
  double squared_error(const CameraPoseFocal& cam, int i) const {
    const Eigen::Vector3d p = cam.R * X_[i] + cam.t;
    if (!(p.z() > 0.0)) return std::numeric_limits<double>::infinity();
    const double iz = 1.0 / p.z();
    const double du = cam.focal * p.x() * iz - x_[i].x();
    const double dv = cam.focal * p.y() * iz - x_[i].y();
    return du * du + dv * dv;
  }

  void configure_refinement(const RefineStage& stage) {
    refine_.loss = stage.loss;
    refine_.loss_scale = tau_;
    refine_.max_iterations = stage.iterations;
    refine_.function_tolerance = stage.tolerance;
  }

  const std::vector<Eigen::Vector2d>& x_;
  const std::vector<Eigen::Vector3d>& X_;
  const int n_;
  const double tau_, tau2_, min_focal_, max_focal_;
  P35POptions solver_;
  RefineOptions refine_;
  std::array<Eigen::Vector2d, 4> sample_x_;
  std::array<Eigen::Vector3d, 4> sample_X_;
  std::vector<int> inliers_, previous_;
};

// ---- The LO-RANSAC loop ------------------------------------------------------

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

// Four distinct indices in [0, n), drawn in turn (a repeat is drawn again).
void draw_sample(std::mt19937_64& rng, int n, std::array<int, 4>* sample) {
  for (int k = 0; k < 4; ++k) {
    int index;
    bool repeated;
    do {
      index = static_cast<int>(uniform_index(rng, n));
      repeated = false;
      for (int j = 0; j < k; ++j) repeated |= (*sample)[j] == index;
    } while (repeated);
    (*sample)[k] = index;
  }
}

// Scores `model` against *best (stopping once it cannot win) and takes its place if lower.
bool replace_if_better(const PoseFocalEstimator& estimator, const CameraPoseFocal& model,
                       ScoredModel* best) {
  int num_inliers = 0;
  const double score = estimator.score_model(model, estimator.tau2(), best->score, &num_inliers);
  if (!(score < best->score)) return false;
  best->camera = model;
  best->score = score;
  best->num_inliers = num_inliers;
  return true;
}

struct RansacResult {
  ScoredModel best;  // scored at max_error
  int num_iterations = 0;
  int num_hypotheses = 0;
};

RansacResult run_lo_ransac(PoseFocalEstimator& estimator, const RansacOptions& options) {
  const int n = estimator.num_points();
  const int lo_min_inliers = std::max(options.min_num_inliers, kMinRefineInliers);
  std::mt19937_64 rng(options.seed);
  std::vector<CameraPoseFocal> models;
  models.reserve(10);
  std::array<int, 4> sample;
  RansacResult result;
  ScoredModel& best = result.best;
  bool best_is_optimized = false;
  int required = options.max_iterations;
  int& iteration = result.num_iterations;
  for (; iteration < options.max_iterations; ++iteration) {
    if (iteration >= options.min_iterations && iteration >= required) break;
    draw_sample(rng, n, &sample);
    // A sample made only of inliers of the locally optimised best model would
    // at best reproduce it (LO already fit those points): count it as an
    // iteration but skip the solver, which dominates the run time.
    if (best_is_optimized && estimator.fits_all(best.camera, sample)) continue;
    if (!estimator.generate_models(sample, &models)) continue;
    for (const CameraPoseFocal& model : models) {
      if (!estimator.is_plausible(model)) continue;
      ++result.num_hypotheses;
      if (!replace_if_better(estimator, model, &best)) continue;
      best_is_optimized = options.local_optimization && best.num_inliers >= lo_min_inliers;
      if (best_is_optimized) estimator.refine_model(kLocalOptimization, estimator.tau2(), &best);
      required = required_iterations(best.num_inliers, n, options);
    }
  }
  // A best model short of min_num_inliers was never optimised: a minimal sample's model can
  // count fewer inliers than the model those inliers give (noisy, ill-conditioned 4-point
  // samples of a narrow field of view), so it is judged after LO, as every accepted model is.
  // Only here, after the search: optimised earlier, its inflated count would end the search
  // before a better sample is drawn.
  if (options.local_optimization && !best_is_optimized && best.num_inliers >= kMinRefineInliers)
    estimator.refine_model(kLocalOptimization, estimator.tau2(), &best);
  return result;
}

// The final refinement: on the points within refinement_error_factor *
// max_error, each round kept if it lowers the MSAC score at that threshold.
void refine_final(PoseFocalEstimator& estimator, const RansacOptions& options,
                  CameraPoseFocal* camera) {
  const double wide2 =
      options.refinement_error_factor * options.refinement_error_factor * estimator.tau2();
  ScoredModel wide;
  wide.camera = *camera;
  wide.score = estimator.score_model(wide.camera, wide2, std::numeric_limits<double>::infinity(),
                                     &wide.num_inliers);
  estimator.refine_model(kFinalRefinement, wide2, &wide);
  *camera = wide.camera;
}

void write_estimate(const CameraPoseFocal& camera, const std::vector<int>& inliers, int n,
                    PoseFocalEstimate* estimate) {
  estimate->camera = camera;
  estimate->inlier_mask.assign(n, 0);
  for (int i : inliers) estimate->inlier_mask[i] = 1;
  estimate->num_inliers = static_cast<int>(inliers.size());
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
  Normalization norm;
  if (!find_normalization(x, X, &norm)) return false;
  // The normalised points carry the rounding error of the input, scaled by 1/d.
  const double noise = rounding_noise(X);
  if (is_degenerate_point_set(X, nullptr, noise)) return false;
  std::vector<Eigen::Vector2d> xn;
  std::vector<Eigen::Vector3d> Xn;
  normalize_points(x, X, norm, &xn, &Xn);

  PoseFocalEstimator estimator(xn, Xn, options, norm.inv_image_scale);
  const RansacResult ransac = run_lo_ransac(estimator, options);
  estimate->num_iterations = ransac.num_iterations;
  estimate->num_hypotheses = ransac.num_hypotheses;
  if (ransac.best.num_inliers < options.min_num_inliers || ransac.best.num_inliers < 4)
    return false;

  CameraPoseFocal camera = ransac.best.camera;
  if (options.final_refinement) refine_final(estimator, options, &camera);
  std::vector<int> inliers;
  estimator.collect_inliers(camera, estimator.tau2(), &inliers);
  if (static_cast<int>(inliers.size()) < options.min_num_inliers ||
      is_degenerate_point_set(Xn, &inliers, noise / norm.world_scale))
    return false;
  const CameraPoseFocal out = to_input_frame(camera, norm);
  if (!is_finite(out)) return false;
  write_estimate(out, inliers, n, estimate);
  return true;
}

}  // namespace p35p
