// LO-RANSAC estimation of camera pose + one focal length from many 2D-3D
// matches, with P3.5P (and its 8th-coordinate filter) as the minimal solver.
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "p35p/types.h"

namespace p35p {

// The estimator's options and their defaults: the one definition (the Python
// RansacOptions reads its defaults from this struct through the bindings).
struct RansacOptions {
  double max_error = 4.0;          // inlier threshold, pixels (reprojection error)
  double confidence = 0.9999;      // for adaptive termination
  int min_iterations = 50;
  int max_iterations = 10000;
  int min_num_inliers = 6;         // fewer -> no model
  std::uint64_t seed = 0;          // same seed, same input -> same result
  double filter_epsilon = 0.01;    // P3.5P filter threshold (times focal)
  bool local_optimization = true;  // LM refinement when a new best model appears
  bool final_refinement = true;    // LM on all inliers at the end
  // The final refinement fits the points within this multiple of max_error
  // (with a robust loss of scale max_error): where the 3D points carry errors
  // (triangulated structure), true inliers fall beyond max_error and still pin
  // the focal. The returned inliers are those within max_error. 1 = max_error;
  // 3 chosen by measurement (docs/benchmarks.md, triangulated planes).
  double refinement_error_factor = 3.0;
  // Plausibility bounds on the focal length (pixels); hypotheses outside are
  // rejected before scoring. 0 / inf mean unbounded.
  double min_focal = 0.0;
  double max_focal = std::numeric_limits<double>::infinity();
  // Optional prior focal (pixels, > 0 to enable) with a relative standard
  // deviation, added to the refinement cost as ((f - prior) / (sigma*prior))^2.
  double focal_prior = 0.0;
  double focal_prior_sigma = 0.1;
};

// "" when `options` can be used, else what is wrong, naming the first bad
// option and its value (the bindings raise it as ValueError).
std::string check_options(const RansacOptions& options);

struct PoseFocalEstimate {
  CameraPoseFocal camera;
  std::vector<char> inlier_mask;  // one per correspondence
  int num_inliers = 0;
  int num_iterations = 0;
  int num_hypotheses = 0;         // models scored (after the P3.5P filter and focal bounds)
};

// x: N image points centred at the principal point (pixels), X: N world points.
// Returns false (estimate untouched apart from counters) when no model reaches
// min_num_inliers, or when check_options rejects the options. The points are
// assumed validated (finite, N >= 4, equal sizes); the caller (bindings)
// checks and reports. Never throws.
bool estimate_pose_focal(const std::vector<Eigen::Vector2d>& x,
                         const std::vector<Eigen::Vector3d>& X, const RansacOptions& options,
                         PoseFocalEstimate* estimate);

}  // namespace p35p
