// P3.5P minimal solver (C. Wu, "P3.5P: Pose Estimation with Unknown Focal
// Length", CVPR 2015): pose + focal length from 7 image coordinates of 4
// known 3D points; the 8th coordinate filters the candidates.
#pragma once

#include <array>
#include <vector>

#include <Eigen/Core>

#include "p35p/types.h"

namespace p35p {

// Which coordinate of the 4th image point is used for solving (the "half"
// point); the other one is the filtering coordinate.
enum class HalfCoordinate { X = 0, Y = 1 };

struct P35POptions {
  // Reject candidates whose filtering-coordinate error exceeds epsilon * focal,
  // or with any of the 4 depths <= 0. When false, every real candidate with a
  // finite, positive focal is returned (depth signs not checked).
  bool filter = true;
  double epsilon = 0.01;
  HalfCoordinate half = HalfCoordinate::X;
};

enum class P35PStatus {
  kOk = 0,          // solved (the solution list may still be empty after filtering)
  kNonFinite,       // NaN or inf in the input
  kDegenerate,      // rank(D) <= 1 (Sec. 4.4): collinear / repeated points etc.
  kTemplateFailed,  // elimination template rank-deficient even after the auxiliary rotation
  // Coplanar points seen (nearly) head-on: the focal trades off against the
  // depth and is not determined by the input; no solutions are returned.
  kFocalUnobservable,
};

const char* to_string(P35PStatus status);

// x: 4 image points, centred at the principal point (pixels).
// X: 4 world points. Appends nothing else: `solutions` is cleared first.
// Returns the number of solutions written. Never throws, never writes NaN.
int solve_p35p(const std::array<Eigen::Vector2d, 4>& x, const std::array<Eigen::Vector3d, 4>& X,
               const P35POptions& options, std::vector<CameraPoseFocal>* solutions,
               P35PStatus* status = nullptr);

}  // namespace p35p
