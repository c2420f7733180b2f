// Levenberg-Marquardt refinement of camera pose + focal length on 2D-3D
// correspondences, with a robust loss and an optional focal prior. Internal to
// the estimator (runs inside RANSAC, so it is allocation-free and small).
#pragma once

#include <vector>

#include <Eigen/Core>

#include "p35p/types.h"

namespace p35p {

enum class RobustLoss { kTrivial, kHuber, kCauchy };

struct RefineOptions {
  RobustLoss loss = RobustLoss::kCauchy;
  double loss_scale = 1.0;  // residual norm where the loss turns robust (image units)
  int max_iterations = 10;  // LM iterations (accepted or rejected steps)
  // Stop when the relative cost decrease (actual, or predicted by the
  // Gauss-Newton model) or the relative step falls below these.
  double function_tolerance = 1e-10;
  double step_tolerance = 1e-10;
  // Focal prior ((f - prior) / (sigma * prior))^2, disabled when prior <= 0.
  // The prior residual is multiplied by prior_residual_scale so it lives in
  // the units of the reprojection residuals (1/s when the image was scaled by
  // 1/s), keeping the cost that of the caller's pixel units.
  double focal_prior = 0.0;
  double focal_prior_sigma = 0.1;
  double prior_residual_scale = 1.0;
};

struct RefineSummary {
  double initial_cost = 0.0;
  double final_cost = 0.0;
  int iterations = 0;
};

// Refines camera (R, t, focal) on the correspondences listed in `indices`
// (all when `indices` is null). Rotation is updated as exp([w]x) R, focal as
// f * exp(d), so f stays positive. Residuals with the point at depth <= 0 cost
// a constant and have no Jacobian. Returns false (camera untouched) when the
// problem is empty or the initial cost is not finite.
bool refine_pose_focal(const std::vector<Eigen::Vector2d>& x, const std::vector<Eigen::Vector3d>& X,
                       const std::vector<int>* indices, const RefineOptions& options,
                       CameraPoseFocal* camera, RefineSummary* summary = nullptr);

}  // namespace p35p
