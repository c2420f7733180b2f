// Tests of the LO-RANSAC pose + focal estimator and of its LM refinement on
// synthetic scenes (1920x1080 image, principal point at the centre, focal from
// a 30-90 degree horizontal field of view). Plain main: exit code != 0 on
// failure; prints the figures it measures.
//   test_pose_focal_ransac [--refine-only] [--trials N]
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include <Eigen/Geometry>

// Internal header (not under include/): reached relative to this file.
#include "../src/estimators/refine_pose_focal.h"
#include "p35p/pose_focal_ransac.h"

namespace {

using Eigen::Vector2d;
using Eigen::Vector3d;
using p35p::CameraPoseFocal;

constexpr double kPi = 3.14159265358979323846;
constexpr double kHalfW = 960.0, kHalfH = 540.0;

int g_failures = 0;

void check(bool ok, const std::string& what) {
  if (!ok) {
    ++g_failures;
    std::printf("FAIL: %s\n", what.c_str());
  }
}

enum class SceneType { kGeneral, kPlanar, kNearPlanar };
const char* scene_name(SceneType t) {
  switch (t) {
    case SceneType::kGeneral: return "general";
    case SceneType::kPlanar: return "planar";
    case SceneType::kNearPlanar: return "nearplanar";
  }
  return "?";
}

struct Scene {
  CameraPoseFocal gt;
  std::vector<Vector2d> x;
  std::vector<Vector3d> X;
  std::vector<char> inlier;  // not replaced by an outlier
};

Eigen::Matrix3d random_rotation(std::mt19937_64& rng) {
  std::normal_distribution<double> n01;
  Eigen::Quaterniond q(n01(rng), n01(rng), n01(rng), n01(rng));
  q.normalize();
  return q.toRotationMatrix();
}

Vector2d project(const CameraPoseFocal& cam, const Vector3d& X) {
  const Vector3d p = cam.R * X + cam.t;
  return cam.focal * p.head<2>() / p.z();
}

// Points are drawn as pixels in the image, then lifted to a depth (general:
// uniform in [D/2, 3D/2]) or onto a plane tilted by 15-40 degrees about a
// random axis parallel to the image; near-planar adds 3D noise of 1e-3 of the
// plane's extent. Outliers replace image points by uniform pixels.
Scene make_scene(std::mt19937_64& rng, SceneType type, int n, double outlier_ratio, double sigma,
                 double min_tilt_deg = 15.0, double max_tilt_deg = 40.0) {
  std::uniform_real_distribution<double> u01(0.0, 1.0);
  std::normal_distribution<double> n01;
  Scene s;
  const double fov = (30.0 + 60.0 * u01(rng)) * kPi / 180.0;
  s.gt.focal = kHalfW / std::tan(0.5 * fov);
  s.gt.R = random_rotation(rng);
  const Vector3d center(20.0 * u01(rng) - 10.0, 20.0 * u01(rng) - 10.0, 20.0 * u01(rng) - 10.0);
  s.gt.t = -s.gt.R * center;
  const double depth = 5.0 + 15.0 * u01(rng);

  Vector3d normal(0, 0, 1);
  if (type != SceneType::kGeneral) {
    const double a = 2.0 * kPi * u01(rng);
    const double tilt = (min_tilt_deg + (max_tilt_deg - min_tilt_deg) * u01(rng)) * kPi / 180.0;
    normal = Eigen::AngleAxisd(tilt, Vector3d(std::cos(a), std::sin(a), 0.0)) * normal;
  }
  std::vector<Vector3d> cam_pts;
  while (static_cast<int>(cam_pts.size()) < n) {
    const Vector3d ray((2.0 * u01(rng) - 1.0) * kHalfW / s.gt.focal,
                       (2.0 * u01(rng) - 1.0) * kHalfH / s.gt.focal, 1.0);
    if (type == SceneType::kGeneral) {
      cam_pts.push_back(depth * (0.5 + u01(rng)) * ray);
    } else {
      const double c = normal.dot(ray);
      if (c < 0.25 * ray.norm()) continue;  // keep away from grazing rays
      cam_pts.push_back(depth / c * ray);
    }
  }
  if (type == SceneType::kNearPlanar) {
    Vector3d mean = Vector3d::Zero();
    for (const auto& p : cam_pts) mean += p;
    mean /= n;
    double rms = 0.0;
    for (const auto& p : cam_pts) rms += (p - mean).squaredNorm();
    const double extent = std::sqrt(rms / n);
    for (auto& p : cam_pts) p += 1e-3 * extent * Vector3d(n01(rng), n01(rng), n01(rng));
  }
  for (const auto& p : cam_pts) {
    const Vector3d X = s.gt.R.transpose() * (p - s.gt.t);
    s.X.push_back(X);
    s.x.push_back(project(s.gt, X) + sigma * Vector2d(n01(rng), n01(rng)));
  }
  s.inlier.assign(n, 1);
  std::vector<int> order(n);
  for (int i = 0; i < n; ++i) order[i] = i;
  std::shuffle(order.begin(), order.end(), rng);
  const int num_out = static_cast<int>(std::lround(outlier_ratio * n));
  for (int k = 0; k < num_out; ++k) {
    const int i = order[k];
    s.inlier[i] = 0;
    s.x[i] = Vector2d((2.0 * u01(rng) - 1.0) * kHalfW, (2.0 * u01(rng) - 1.0) * kHalfH);
  }
  return s;
}

double rotation_error_deg(const Eigen::Matrix3d& A, const Eigen::Matrix3d& B) {
  // Via the quaternion (atan2): acos of the trace loses precision near 0.
  return Eigen::AngleAxisd(Eigen::Matrix3d(A * B.transpose())).angle() * 180.0 / kPi;
}

double focal_error(const CameraPoseFocal& est, const CameraPoseFocal& gt) {
  return std::abs(est.focal - gt.focal) / gt.focal;
}

bool accurate(const CameraPoseFocal& est, const CameraPoseFocal& gt) {
  return focal_error(est, gt) < 0.01 && rotation_error_deg(est.R, gt.R) < 0.5;
}

CameraPoseFocal perturb(std::mt19937_64& rng, const CameraPoseFocal& cam, double rot_deg,
                        double t_rel, double f_rel) {
  std::normal_distribution<double> n01;
  CameraPoseFocal out = cam;
  Vector3d axis(n01(rng), n01(rng), n01(rng));
  axis.normalize();
  out.R = Eigen::AngleAxisd(rot_deg * kPi / 180.0, axis).toRotationMatrix() * cam.R;
  Vector3d dir(n01(rng), n01(rng), n01(rng));
  out.t = cam.t + t_rel * cam.t.norm() * dir.normalized();
  out.focal = cam.focal * (1.0 + f_rel);
  return out;
}

std::vector<int> inlier_indices(const Scene& s) {
  std::vector<int> idx;
  for (int i = 0; i < static_cast<int>(s.inlier.size()); ++i)
    if (s.inlier[i]) idx.push_back(i);
  return idx;
}

// ---------------------------------------------------------------- refinement

void test_refinement() {
  std::printf("== refinement (LM on pose + log focal) ==\n");
  std::mt19937_64 rng(7);
  const SceneType types[] = {SceneType::kGeneral, SceneType::kPlanar, SceneType::kNearPlanar};
  for (SceneType type : types) {
    // Noise-free: from a far start, must converge to the truth (this also
    // validates the analytic Jacobian: a wrong one stalls well before 1e-9).
    int converged = 0, trials = 50, iters_sum = 0;
    for (int trial = 0; trial < trials; ++trial) {
      const Scene s = make_scene(rng, type, 100, 0.0, 0.0);
      CameraPoseFocal cam = perturb(rng, s.gt, 3.0, 0.05, 0.15);
      p35p::RefineOptions ro;
      ro.loss = p35p::RobustLoss::kTrivial;
      ro.max_iterations = 30;
      p35p::RefineSummary sum;
      const bool ok = p35p::refine_pose_focal(s.x, s.X, nullptr, ro, &cam, &sum);
      iters_sum += sum.iterations;
      if (ok && focal_error(cam, s.gt) < 1e-9 && rotation_error_deg(cam.R, s.gt.R) < 1e-7 &&
          sum.final_cost <= sum.initial_cost)
        ++converged;
    }
    std::printf("  %-10s noise-free from (3 deg, 5%% t, 15%% f): converged %d/%d, "
                "mean iters %.1f\n",
                scene_name(type), converged, trials, double(iters_sum) / trials);
    check(converged == trials, std::string("noise-free refinement converges: ") + scene_name(type));

    // sigma = 1 px with 30 % outliers, Cauchy on all points vs. the least
    // squares optimum on the true inliers.
    int robust_ok = 0;
    double worst_df = 0.0;
    for (int trial = 0; trial < trials; ++trial) {
      const Scene s = make_scene(rng, type, 200, 0.3, 1.0);
      const CameraPoseFocal start = perturb(rng, s.gt, 1.0, 0.02, 0.05);
      p35p::RefineOptions ls;
      ls.loss = p35p::RobustLoss::kTrivial;
      ls.max_iterations = 50;
      CameraPoseFocal oracle = s.gt;
      const std::vector<int> idx = inlier_indices(s);
      p35p::refine_pose_focal(s.x, s.X, &idx, ls, &oracle);
      p35p::RefineOptions ro;
      ro.loss = p35p::RobustLoss::kCauchy;
      ro.loss_scale = 4.0;
      ro.max_iterations = 50;
      CameraPoseFocal cam = start;
      p35p::refine_pose_focal(s.x, s.X, nullptr, ro, &cam);
      const double df = std::abs(cam.focal - oracle.focal) / oracle.focal;
      worst_df = std::max(worst_df, df);
      if (df < 0.005 && rotation_error_deg(cam.R, oracle.R) < 0.25) ++robust_ok;
    }
    std::printf("  %-10s robust (Cauchy, 30%% outliers, 1 px): near LSQ optimum %d/%d, "
                "worst |df|/f %.2e\n",
                scene_name(type), robust_ok, trials, worst_df);
    check(robust_ok >= trials - 1,
          std::string("robust refinement matches LSQ optimum: ") + scene_name(type));
  }

  // Focal prior: a tight prior pins f, a loose one leaves the data in charge.
  {
    const Scene s = make_scene(rng, SceneType::kGeneral, 100, 0.0, 0.5);
    p35p::RefineOptions ro;
    ro.max_iterations = 50;
    ro.loss_scale = 4.0;
    ro.focal_prior = 1.2 * s.gt.focal;
    ro.focal_prior_sigma = 1e-5;
    CameraPoseFocal tight = s.gt;
    p35p::refine_pose_focal(s.x, s.X, nullptr, ro, &tight);
    ro.focal_prior_sigma = 10.0;
    CameraPoseFocal loose = s.gt;
    p35p::refine_pose_focal(s.x, s.X, nullptr, ro, &loose);
    std::printf("  focal prior 1.2 f: tight sigma -> f/f_gt %.5f, loose sigma -> f/f_gt %.5f\n",
                tight.focal / s.gt.focal, loose.focal / s.gt.focal);
    check(std::abs(tight.focal / s.gt.focal - 1.2) < 1e-3, "tight focal prior pins f");
    check(std::abs(loose.focal / s.gt.focal - 1.0) < 5e-3,
          "loose focal prior leaves f to the data");
  }
  // Guards: empty set and non-positive focal are refused, camera untouched.
  {
    const Scene s = make_scene(rng, SceneType::kGeneral, 20, 0.0, 0.0);
    const std::vector<int> none;
    CameraPoseFocal cam = s.gt;
    check(!p35p::refine_pose_focal(s.x, s.X, &none, p35p::RefineOptions(), &cam),
          "refine on empty set returns false");
    cam.focal = -1.0;
    check(!p35p::refine_pose_focal(s.x, s.X, nullptr, p35p::RefineOptions(), &cam) &&
              cam.focal == -1.0,
          "refine with focal <= 0 returns false");
  }
}

// -------------------------------------------------------------------- RANSAC

struct Tally {
  int trials = 0, accurate = 0, oracle_accurate = 0, at_optimum = 0;
  int lost = 0;  // the oracle is accurate, the estimate is not
  long tp = 0, fp = 0, fn = 0;
  std::vector<double> ms, focal_err;
};

void run_config(std::mt19937_64& rng, SceneType type, int n, double outliers, double sigma,
                int trials, Tally* t) {
  p35p::RansacOptions opt;
  opt.max_error = std::max(4.0, 3.0 * sigma);
  for (int k = 0; k < trials; ++k) {
    const Scene s = make_scene(rng, type, n, outliers, sigma);
    opt.seed = rng();
    p35p::PoseFocalEstimate est;
    const auto t0 = std::chrono::steady_clock::now();
    const bool ok = p35p::estimate_pose_focal(s.x, s.X, opt, &est);
    const auto t1 = std::chrono::steady_clock::now();
    t->ms.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
    ++t->trials;
    // What the data allows: least squares from the truth on the true inliers.
    CameraPoseFocal oracle = s.gt;
    p35p::RefineOptions ls;
    ls.loss = p35p::RobustLoss::kTrivial;
    ls.max_iterations = 30;
    const std::vector<int> idx = inlier_indices(s);
    p35p::refine_pose_focal(s.x, s.X, &idx, ls, &oracle);
    const bool oracle_ok = accurate(oracle, s.gt);
    if (oracle_ok) ++t->oracle_accurate;
    if (!ok) {
      t->fn += static_cast<long>(idx.size());
      t->focal_err.push_back(1.0);
      if (oracle_ok) ++t->lost;
      continue;
    }
    check(est.camera.R.allFinite() && est.camera.t.allFinite() && std::isfinite(est.camera.focal),
          "finite estimate");
    if (accurate(est.camera, s.gt))
      ++t->accurate;
    else if (oracle_ok)
      ++t->lost;
    // Estimator quality independent of what the data allow: at the optimum.
    if (focal_error(est.camera, oracle) < 2.5e-3 &&
        rotation_error_deg(est.camera.R, oracle.R) < 0.1)
      ++t->at_optimum;
    t->focal_err.push_back(focal_error(est.camera, s.gt));
    int count = 0;
    for (int i = 0; i < n; ++i) {
      count += est.inlier_mask[i] != 0;
      if (est.inlier_mask[i] && s.inlier[i]) ++t->tp;
      if (est.inlier_mask[i] && !s.inlier[i]) ++t->fp;
      if (!est.inlier_mask[i] && s.inlier[i]) ++t->fn;
    }
    check(count == est.num_inliers, "num_inliers matches the mask");
  }
}

double median(std::vector<double> v) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

void test_ransac_accuracy(int trials) {
  std::printf("== RANSAC accuracy (success: |df|/f < 1%% and rotation < 0.5 deg; "
              "threshold max(4, 3 sigma) px) ==\n");
  std::printf("  oracle: least squares from the truth on the true inliers (what the data allow);\n"
              "  at-opt: estimate within 0.25 %% focal / 0.1 deg of the oracle;\n"
              "  lost: trials where the oracle succeeds and the estimate does not\n");
  std::printf("  %-10s %4s %5s %5s | %7s %7s %7s %7s %9s %7s %7s %8s\n", "scene", "N", "outl",
              "sigma", "success", "oracle", "at-opt", "lost", "med df/f", "prec", "recall",
              "med ms");
  std::mt19937_64 rng(2024);
  const SceneType types[] = {SceneType::kGeneral, SceneType::kPlanar, SceneType::kNearPlanar};
  const int sizes[] = {50, 200};
  const double outlier_ratios[] = {0.0, 0.3, 0.5, 0.6};
  const double sigmas[] = {0.0, 1.0, 2.0};
  for (SceneType type : types)
    for (int n : sizes)
      for (double outl : outlier_ratios)
        for (double sigma : sigmas) {
          const bool target = sigma <= 1.0 && outl <= 0.5;
          Tally t;
          run_config(rng, type, n, outl, sigma, target ? trials : std::max(1, trials / 4), &t);
          const double success = double(t.accurate) / t.trials;
          const double oracle = double(t.oracle_accurate) / t.trials;
          const double at_opt = double(t.at_optimum) / t.trials;
          const double prec = t.tp + t.fp ? double(t.tp) / (t.tp + t.fp) : 0.0;
          const double rec = t.tp + t.fn ? double(t.tp) / (t.tp + t.fn) : 0.0;
          std::printf("  %-10s %4d %4.0f%% %5.1f | %6.1f%% %6.1f%% %6.1f%% %7d %9.2e %7.4f "
                      "%7.4f %8.3f\n",
                      scene_name(type), n, 100 * outl, sigma, 100 * success, 100 * oracle,
                      100 * at_opt, t.lost, median(t.focal_err), prec, rec, median(t.ms));
          char cfg_buf[96];
          std::snprintf(cfg_buf, sizeof cfg_buf, "%s N=%d outliers=%.0f%% sigma=%.1f",
                        scene_name(type), n, 100 * outl, sigma);
          const std::string cfg = cfg_buf;
          if (target) {
            // The 99 % target wherever least squares from the truth gets
            // (nearly) every trial; everywhere, at most 3 % of the trials it
            // gets lost, and the estimate at that optimum in 95 %.
            check(oracle < 0.995 || success >= 0.99, "success rate " + cfg);
            check(t.lost <= std::max(2, 3 * t.trials / 100), "trials lost vs. the oracle " + cfg);
            check(t.trials - t.at_optimum <= std::max(2, 5 * t.trials / 100),
                  "estimate at the least-squares optimum " + cfg);
          }
          if (outl <= 0.6) {
            check(prec >= 0.95, "inlier precision " + cfg);
            check(rec >= 0.95, "inlier recall " + cfg);
          }
        }
}

// ------------------------------------------------------------------- misc

bool same_estimate(const p35p::PoseFocalEstimate& a, const p35p::PoseFocalEstimate& b) {
  return a.camera.R == b.camera.R && a.camera.t == b.camera.t && a.camera.focal == b.camera.focal &&
         a.inlier_mask == b.inlier_mask && a.num_inliers == b.num_inliers &&
         a.num_iterations == b.num_iterations && a.num_hypotheses == b.num_hypotheses;
}

void test_determinism() {
  std::printf("== determinism ==\n");
  std::mt19937_64 rng(99);
  int identical = 0, trials = 20;
  for (int k = 0; k < trials; ++k) {
    const SceneType type = k % 2 ? SceneType::kPlanar : SceneType::kGeneral;
    const Scene s = make_scene(rng, type, 100, 0.4, 1.0);
    p35p::RansacOptions opt;
    opt.seed = 12345 + k;
    p35p::PoseFocalEstimate a, b;
    const bool oka = p35p::estimate_pose_focal(s.x, s.X, opt, &a);
    const bool okb = p35p::estimate_pose_focal(s.x, s.X, opt, &b);
    if (oka == okb && same_estimate(a, b)) ++identical;
  }
  std::printf("  same seed + input -> identical result: %d/%d\n", identical, trials);
  check(identical == trials, "same seed gives identical results");
}

void test_degenerate() {
  std::printf("== degenerate inputs ==\n");
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> u(-1.0, 1.0);
  p35p::RansacOptions opt;
  const Scene base = make_scene(rng, SceneType::kGeneral, 50, 0.0, 0.0);
  auto run = [&](const std::vector<Vector2d>& x, const std::vector<Vector3d>& X, const char* name) {
    p35p::PoseFocalEstimate est;
    const bool ok = p35p::estimate_pose_focal(x, X, opt, &est);
    std::printf("  %-40s -> %s\n", name, ok ? "true" : "false");
    return ok;
  };
  {
    std::vector<Vector3d> X(50, Vector3d(1.0, 2.0, 3.0));
    check(!run(base.x, X, "all 3D points identical"), "identical 3D points -> false");
  }
  {
    // Points on a 3D line, projected exactly by a valid camera.
    std::vector<Vector3d> X;
    std::vector<Vector2d> x;
    const Vector3d a = base.X[0], b = base.X[1];
    for (int i = 0; i < 50; ++i) {
      X.push_back(a + (i / 49.0) * (b - a));
      x.push_back(project(base.gt, X.back()));
    }
    check(!run(x, X, "collinear 3D points (exact projections)"), "collinear 3D points -> false");
  }
  {
    std::vector<Vector2d> x(50, Vector2d(100.0, -50.0));
    check(!run(x, base.X, "all image points identical"), "identical image points -> false");
    std::vector<Vector2d> zero(50, Vector2d::Zero());
    check(!run(zero, base.X, "all image points at the principal point"),
          "zero image points -> false");
  }
  {
    std::vector<Vector2d> x(base.x.begin(), base.x.begin() + 3);
    std::vector<Vector3d> X(base.X.begin(), base.X.begin() + 3);
    check(!run(x, X, "3 correspondences"), "N < 4 -> false");
  }
  {
    std::vector<Vector2d> x(base.x.begin(), base.x.begin() + 4);
    std::vector<Vector3d> X(base.X.begin(), base.X.begin() + 4);
    check(!run(x, X, "4 correspondences (< min_num_inliers)"), "N = 4 < min_num_inliers -> false");
  }
  {
    std::vector<Vector2d> x;
    std::vector<Vector3d> X;
    for (int i = 0; i < 100; ++i) {
      x.emplace_back(kHalfW * u(rng), kHalfH * u(rng));
      X.emplace_back(u(rng), u(rng), u(rng));
    }
    p35p::PoseFocalEstimate est;
    const bool ok = p35p::estimate_pose_focal(x, X, opt, &est);
    std::printf("  %-40s -> %s (%d inliers)\n", "pure noise", ok ? "true" : "false",
                est.num_inliers);
    check(!ok || (est.camera.R.allFinite() && std::isfinite(est.camera.focal)),
          "pure noise: finite");
  }
  {
    // Focal bounds that exclude the truth: no model may violate them.
    const Scene s = make_scene(rng, SceneType::kGeneral, 100, 0.2, 0.5);
    p35p::RansacOptions bounded;
    bounded.min_focal = 2.0 * s.gt.focal;
    p35p::PoseFocalEstimate est;
    const bool ok = p35p::estimate_pose_focal(s.x, s.X, bounded, &est);
    std::printf("  %-40s -> %s\n", "focal bounds excluding the truth", ok ? "true" : "false");
    check(!ok || est.camera.focal >= bounded.min_focal, "focal bounds respected");
  }
}

// Portrait images (the estimator then solves with half = Y) and the focal
// prior (weakly observed focal: planar scenes, N = 50).
void test_portrait_and_prior(int trials) {
  std::printf("== portrait images, focal prior ==\n");
  std::mt19937_64 rng(31);
  int portrait_ok = 0;
  const Eigen::Matrix3d rz = Eigen::AngleAxisd(0.5 * kPi, Vector3d::UnitZ()).toRotationMatrix();
  for (int k = 0; k < trials; ++k) {
    Scene s = make_scene(rng, SceneType::kGeneral, 100, 0.3, 1.0);
    // Rotating the camera by 90 degrees about its axis turns the image portrait.
    s.gt.R = rz * s.gt.R;
    s.gt.t = rz * s.gt.t;
    for (auto& p : s.x) p = Vector2d(-p.y(), p.x());
    p35p::RansacOptions opt;
    opt.seed = k;
    p35p::PoseFocalEstimate est;
    if (p35p::estimate_pose_focal(s.x, s.X, opt, &est) && accurate(est.camera, s.gt)) ++portrait_ok;
  }
  std::printf("  portrait general N=100 30%% outliers 1 px: success %d/%d\n", portrait_ok, trials);
  check(portrait_ok >= trials - 1, "portrait images");

  int plain_ok = 0, prior_ok = 0;
  std::normal_distribution<double> n01;
  for (int k = 0; k < trials; ++k) {
    const Scene s = make_scene(rng, SceneType::kPlanar, 50, 0.3, 1.0);
    p35p::RansacOptions opt;
    opt.seed = k;
    p35p::PoseFocalEstimate plain, prior;
    if (p35p::estimate_pose_focal(s.x, s.X, opt, &plain) && accurate(plain.camera, s.gt))
      ++plain_ok;
    // A prior that is itself 0.5 % off on average, with a 1 % sigma.
    opt.focal_prior = s.gt.focal * (1.0 + 0.005 * n01(rng));
    opt.focal_prior_sigma = 0.01;
    if (p35p::estimate_pose_focal(s.x, s.X, opt, &prior) && accurate(prior.camera, s.gt))
      ++prior_ok;
  }
  std::printf("  planar N=50 30%% outliers 1 px: success without prior %d/%d, "
              "with 1%% prior %d/%d\n",
              plain_ok, trials, prior_ok, trials);
  check(prior_ok >= plain_ok, "focal prior helps a weakly observed focal");
}

// Each bad value is rejected with a message that names its option.
void test_check_options() {
  check(p35p::check_options(p35p::RansacOptions()).empty(), "default options are valid");
  struct Bad {
    const char* option;
    void (*set)(p35p::RansacOptions*);
  };
  const Bad bad[] = {
      {"max_error", [](p35p::RansacOptions* o) { o->max_error = 0.0; }},
      {"max_error",
       [](p35p::RansacOptions* o) { o->max_error = std::numeric_limits<double>::infinity(); }},
      {"confidence", [](p35p::RansacOptions* o) { o->confidence = 1.0; }},
      {"min_iterations", [](p35p::RansacOptions* o) { o->min_iterations = -1; }},
      {"max_iterations", [](p35p::RansacOptions* o) { o->max_iterations = 0; }},
      {"min_num_inliers", [](p35p::RansacOptions* o) { o->min_num_inliers = 3; }},
      {"refinement_error_factor", [](p35p::RansacOptions* o) { o->refinement_error_factor = 0.5; }},
      {"refinement_error_factor",
       [](p35p::RansacOptions* o) { o->refinement_error_factor = std::nan(""); }},
      {"filter_epsilon", [](p35p::RansacOptions* o) { o->filter_epsilon = 0.0; }},
      {"min_focal", [](p35p::RansacOptions* o) { o->min_focal = -1.0; }},
      {"max_focal", [](p35p::RansacOptions* o) { o->max_focal = std::nan(""); }},
      {"focal_prior", [](p35p::RansacOptions* o) { o->focal_prior = -1.0; }},
      {"focal_prior_sigma", [](p35p::RansacOptions* o) { o->focal_prior_sigma = 0.0; }},
  };
  for (const Bad& b : bad) {
    p35p::RansacOptions o;
    b.set(&o);
    const std::string message = p35p::check_options(o);
    check(message.find(b.option) != std::string::npos,
          std::string("bad ") + b.option + " named: '" + message + "'");
  }
  p35p::RansacOptions o;
  o.confidence = 1.5;
  check(p35p::check_options(o) == "confidence must be in (0, 1), got 1.5",
        "message shows the value");
}

}  // namespace

int main(int argc, char** argv) {
  bool refine_only = false;
  int trials = 100;
  for (int i = 1; i < argc; ++i) {
    if (!std::strcmp(argv[i], "--refine-only"))
      refine_only = true;
    else if (!std::strcmp(argv[i], "--trials") && i + 1 < argc)
      trials = std::atoi(argv[++i]);
  }
  test_refinement();
  test_check_options();
  if (!refine_only) {
    test_degenerate();
    test_determinism();
    test_portrait_and_prior(trials);
    test_ransac_accuracy(trials);
  }
  std::printf("%s (%d failure%s)\n", g_failures ? "FAILED" : "OK", g_failures,
              g_failures == 1 ? "" : "s");
  return g_failures ? 1 : 0;
}
