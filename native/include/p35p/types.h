// Shared value types of the native core. Plain Eigen, no Python.
#pragma once

#include <Eigen/Core>

namespace p35p {

// A camera with one unknown focal length, in the standard convention
//   x - c = focal * (R X + t)_xy / (R X + t)_z
// where c is the principal point (image points handed to the solvers are
// already centred, i.e. c = 0).
struct CameraPoseFocal {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();  // cam_from_world rotation
  Eigen::Vector3d t = Eigen::Vector3d::Zero();      // cam_from_world translation
  double focal = 1.0;
  // Error (pixels) of the image coordinate not used to solve: the filtering
  // coordinate of P3.5P. For the estimator: unused (0).
  double residual = 0.0;
};

}  // namespace p35p
