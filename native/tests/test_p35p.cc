// Tests of the P3.5P solver on synthetic data as in the paper (Sec. 5.2):
// camera-frame points in [-2,2]x[-2,2]x[4,8], f in [200, 2000], a random
// similarity to the world. Prints the figures; exits non-zero on failure.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <random>
#include <vector>

#include <Eigen/Geometry>

#include "p35p/p35p.h"

namespace {

using p35p::CameraPoseFocal;
using p35p::HalfCoordinate;
using p35p::P35POptions;
using p35p::P35PStatus;

int g_failures = 0;

void check(bool ok, const char* what) {
  std::printf("  [%s] %s\n", ok ? "ok" : "FAIL", what);
  if (!ok) ++g_failures;
}

struct Instance {
  std::array<Eigen::Vector2d, 4> x;
  std::array<Eigen::Vector3d, 4> X;
  double focal;
};

Eigen::Matrix3d random_rotation(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0.0, 1.0);
  return Eigen::Quaterniond(n(rng), n(rng), n(rng), n(rng)).normalized().toRotationMatrix();
}

// coplanar: common camera-frame z, then the plane rotated about its centroid.
// common_world_z (coplanar only): world coordinates are those of the plane's
// own frame, so that every world point has the same z (Sec. 4.4).
Instance make_instance(std::mt19937_64& rng, bool coplanar, bool common_world_z = false) {
  std::uniform_real_distribution<double> u(-2.0, 2.0), z(4.0, 8.0), f(200.0, 2000.0), s(0.5, 2.0),
      angle(-M_PI, M_PI);
  std::normal_distribution<double> n(0.0, 1.0);
  Instance inst;
  std::array<Eigen::Vector3d, 4> Xc;
  const double z0 = z(rng);
  for (auto& p : Xc) p = Eigen::Vector3d(u(rng), u(rng), coplanar ? z0 : z(rng));
  const Eigen::Vector3d c = (Xc[0] + Xc[1] + Xc[2] + Xc[3]) / 4.0;
  const Eigen::Matrix3d plane = coplanar ? random_rotation(rng) : Eigen::Matrix3d::Identity();
  for (auto& p : Xc) p = plane * (p - c) + c;
  inst.focal = f(rng);
  for (int i = 0; i < 4; ++i) inst.x[i] = inst.focal * Xc[i].head<2>() / Xc[i](2);
  Eigen::Matrix3d Q;
  Eigen::Vector3d b(n(rng), n(rng), n(rng));
  if (common_world_z) {
    // Back to the plane frame (points at z = z0 - c_z), then a similarity
    // that keeps z constant: rotation about z, any translation.
    Q = Eigen::AngleAxisd(angle(rng), Eigen::Vector3d::UnitZ()).toRotationMatrix() *
        plane.transpose();
    b -= Q * c;
  } else {
    Q = random_rotation(rng);
  }
  const double scale = s(rng);
  for (int i = 0; i < 4; ++i) inst.X[i] = scale * (Q * Xc[i] + b);
  return inst;
}

double best_focal_error(const std::vector<CameraPoseFocal>& sols, double focal) {
  double best = std::numeric_limits<double>::infinity();
  for (const auto& s : sols) best = std::min(best, std::abs(s.focal - focal) / focal);
  return best;
}

// Largest reprojection error (pixels) over the 7 coordinates used to solve.
double used_coordinate_error(const Instance& inst, const CameraPoseFocal& cam,
                             HalfCoordinate half) {
  double worst = 0.0;
  for (int i = 0; i < 4; ++i) {
    const Eigen::Vector3d p = cam.R * inst.X[i] + cam.t;
    const Eigen::Vector2d proj = cam.focal * p.head<2>() / p(2);
    for (int c = 0; c < 2; ++c) {
      if (i == 3 && c != static_cast<int>(half)) continue;
      worst = std::max(worst, std::abs(proj(c) - inst.x[i](c)));
    }
  }
  return worst;
}

bool all_finite(const std::vector<CameraPoseFocal>& sols) {
  for (const auto& s : sols) {
    if (!s.R.allFinite() || !s.t.allFinite() || !std::isfinite(s.focal) ||
        !std::isfinite(s.residual)) {
      return false;
    }
  }
  return true;
}

struct Stats {
  double success_unfiltered = 0, success_filtered = 0;
  double mean_unfiltered = 0, mean_filtered = 0;
  double mean_outlier_filtered = 0, mean_outlier_unfiltered = 0;
  double max_used_error = 0;             // over filtered solutions
  double max_used_error_unfiltered = 0;  // over all solutions
  int not_ok = 0;
  bool finite = true;
};

Stats run_stats(bool coplanar, HalfCoordinate half, int runs, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_int_distribution<int> coord(0, 7);
  std::uniform_int_distribution<int> sign(0, 1);
  P35POptions filtered, unfiltered;
  filtered.half = unfiltered.half = half;
  unfiltered.filter = false;
  Stats st;
  std::vector<CameraPoseFocal> sols;
  for (int r = 0; r < runs; ++r) {
    Instance inst = make_instance(rng, coplanar);
    P35PStatus status;
    p35p::solve_p35p(inst.x, inst.X, unfiltered, &sols, &status);
    if (status != P35PStatus::kOk) ++st.not_ok;
    st.finite = st.finite && all_finite(sols);
    st.mean_unfiltered += sols.size();
    if (best_focal_error(sols, inst.focal) < 1e-8) st.success_unfiltered += 1;
    for (const auto& s : sols) {
      st.max_used_error_unfiltered =
          std::max(st.max_used_error_unfiltered, used_coordinate_error(inst, s, half));
    }
    p35p::solve_p35p(inst.x, inst.X, filtered, &sols, &status);
    st.finite = st.finite && all_finite(sols);
    st.mean_filtered += sols.size();
    if (best_focal_error(sols, inst.focal) < 1e-8) st.success_filtered += 1;
    for (const auto& s : sols) {
      st.max_used_error = std::max(st.max_used_error, used_coordinate_error(inst, s, half));
    }
    // One of the 8 coordinates offset by 100 px.
    const int k = coord(rng);
    inst.x[k / 2](k % 2) += sign(rng) ? 100.0 : -100.0;
    p35p::solve_p35p(inst.x, inst.X, filtered, &sols, &status);
    st.finite = st.finite && all_finite(sols);
    st.mean_outlier_filtered += sols.size();
    p35p::solve_p35p(inst.x, inst.X, unfiltered, &sols, &status);
    st.mean_outlier_unfiltered += sols.size();
  }
  st.success_unfiltered /= runs;
  st.success_filtered /= runs;
  st.mean_unfiltered /= runs;
  st.mean_filtered /= runs;
  st.mean_outlier_filtered /= runs;
  st.mean_outlier_unfiltered /= runs;
  return st;
}

void test_synthetic(bool coplanar, HalfCoordinate half, int runs, std::uint64_t seed) {
  const Stats st = run_stats(coplanar, half, runs, seed);
  std::printf("%s points, half = %s, %d runs:\n", coplanar ? "coplanar" : "general",
              half == HalfCoordinate::X ? "x4" : "y4", runs);
  std::printf("  runs with delta < 1e-8: %.2f%% unfiltered, %.2f%% filtered\n",
              100 * st.success_unfiltered, 100 * st.success_filtered);
  std::printf("  mean solutions: %.3f unfiltered, %.3f filtered\n", st.mean_unfiltered,
              st.mean_filtered);
  std::printf("  with a 100 px outlier: %.3f unfiltered, %.3f filtered\n",
              st.mean_outlier_unfiltered, st.mean_outlier_filtered);
  std::printf("  max error of the 7 used coordinates: %.3g px filtered, %.3g px unfiltered\n",
              st.max_used_error, st.max_used_error_unfiltered);
  std::printf("  status not ok: %d\n", st.not_ok);
  check(st.success_unfiltered >= 0.995, "delta < 1e-8 in >= 99.5% of runs (unfiltered)");
  check(st.success_filtered >= 0.995, "delta < 1e-8 in >= 99.5% of runs (filtered)");
  check(st.mean_unfiltered <= 10.0, "mean unfiltered solutions <= 10");
  check(st.mean_filtered <= 1.3, "mean filtered solutions <= 1.3");
  check(st.mean_outlier_filtered <= 0.2, "mean filtered solutions with an outlier <= 0.2");
  check(st.max_used_error < 1e-6 && st.max_used_error_unfiltered < 1e-6,
        "every solution reprojects the 7 used coordinates to < 1e-6 px");
  check(st.finite, "no NaN/inf in any output");
}

// Image noise, paper Fig. 3 setting (f = 200 px, all real solutions, i.e.
// unfiltered: with f = 200 px the filter tolerance is 2 px): the median
// relative focal error must grow gracefully with the noise. (PoseLib's p4pf
// on such data: median 0.021 at 0.1 px, 0.21 at 1 px.)
void test_noise() {
  std::printf("noisy images (f = 200 px, general points, unfiltered):\n");
  std::mt19937_64 rng(5);
  double previous = 0.0;
  for (double sigma : {0.1, 0.5, 1.0, 2.0}) {
    std::normal_distribution<double> noise(0.0, sigma);
    std::vector<double> errors;
    std::vector<CameraPoseFocal> sols;
    P35POptions opt;
    opt.filter = false;
    for (int r = 0; r < 500; ++r) {
      Instance inst = make_instance(rng, false);
      const double scale = 200.0 / inst.focal;
      inst.focal = 200.0;
      for (auto& p : inst.x) p = scale * p + Eigen::Vector2d(noise(rng), noise(rng));
      p35p::solve_p35p(inst.x, inst.X, opt, &sols);
      errors.push_back(best_focal_error(sols, inst.focal));
    }
    std::sort(errors.begin(), errors.end());
    const double median = errors[errors.size() / 2];
    std::printf("  sigma %.1f px: median delta %.4f\n", sigma, median);
    check(median < 0.25 * sigma && median >= previous, "median focal error grows gracefully");
    previous = median;
  }
}

// The paper's degenerate case (Sec. 4.4): all world points share one z.
void test_common_world_z() {
  std::printf("common world z (coplanar points, world frame = plane frame):\n");
  std::mt19937_64 rng(7);
  int solved = 0, runs = 200;
  std::vector<CameraPoseFocal> sols;
  for (int r = 0; r < runs; ++r) {
    const Instance inst = make_instance(rng, true, true);
    for (HalfCoordinate half : {HalfCoordinate::X, HalfCoordinate::Y}) {
      P35POptions opt;
      opt.half = half;
      P35PStatus status;
      p35p::solve_p35p(inst.x, inst.X, opt, &sols, &status);
      if (status == P35PStatus::kOk && best_focal_error(sols, inst.focal) < 1e-8) ++solved;
    }
    if (r == 0) {
      double z_spread = 0.0;
      for (int i = 1; i < 4; ++i)
        z_spread = std::max(z_spread, std::abs(inst.X[i](2) - inst.X[0](2)));
      check(z_spread < 1e-12, "instance has a common world z");
    }
  }
  std::printf("  solved to delta < 1e-8: %d / %d\n", solved, 2 * runs);
  check(solved >= 0.99 * 2 * runs, "common world z solved via the auxiliary rotation");
}

void expect_failure(const char* name, const Instance& inst) {
  std::vector<CameraPoseFocal> sols(3);
  bool ok = true;
  for (HalfCoordinate half : {HalfCoordinate::X, HalfCoordinate::Y}) {
    for (bool filter : {true, false}) {
      P35POptions opt;
      opt.half = half;
      opt.filter = filter;
      P35PStatus status = P35PStatus::kOk;
      const int n = p35p::solve_p35p(inst.x, inst.X, opt, &sols, &status);
      ok = ok && n == 0 && sols.empty() && status != P35PStatus::kOk;
      if (filter && half == HalfCoordinate::X) {
        std::printf("  %s: status '%s', %d solutions\n", name, p35p::to_string(status), n);
      }
    }
  }
  check(ok, name);
}

void test_degenerate_inputs() {
  std::printf("degenerate and invalid inputs:\n");
  std::mt19937_64 rng(11);
  const Instance good = make_instance(rng, false);

  Instance collinear = good;  // world points on a line, images consistent
  for (int i = 0; i < 4; ++i) {
    collinear.X[i] = Eigen::Vector3d(0.3, -0.2, 5.0) + (0.5 * i - 0.7) * Eigen::Vector3d(1, 2, 0.5);
    collinear.x[i] = 800.0 * collinear.X[i].head<2>() / collinear.X[i](2);
  }
  expect_failure("collinear points", collinear);

  Instance repeated = good;  // two points identical
  repeated.X[2] = repeated.X[1];
  repeated.x[2] = repeated.x[1];
  expect_failure("repeated point", repeated);

  Instance all_same = good;
  for (int i = 1; i < 4; ++i) {
    all_same.X[i] = all_same.X[0];
    all_same.x[i] = all_same.x[0];
  }
  expect_failure("all points identical", all_same);

  Instance nan_image = good;
  nan_image.x[1](0) = std::numeric_limits<double>::quiet_NaN();
  expect_failure("NaN image coordinate", nan_image);
  Instance inf_world = good;
  inf_world.X[3](2) = std::numeric_limits<double>::infinity();
  expect_failure("inf world coordinate", inf_world);
  Instance nan_filter = good;
  nan_filter.x[3](1) = std::numeric_limits<double>::quiet_NaN();  // even the unused one
  expect_failure("NaN filtering coordinate", nan_filter);

  // Random garbage must never produce NaN/inf or crash.
  std::uniform_real_distribution<double> u(-1e3, 1e3);
  bool finite = true;
  std::vector<CameraPoseFocal> sols;
  for (int r = 0; r < 2000; ++r) {
    Instance g;
    for (int i = 0; i < 4; ++i) {
      g.x[i] = Eigen::Vector2d(u(rng), u(rng));
      g.X[i] = Eigen::Vector3d(u(rng), u(rng), u(rng));
    }
    P35POptions opt;
    opt.filter = r % 2 == 0;
    p35p::solve_p35p(g.x, g.X, opt, &sols);
    finite = finite && all_finite(sols);
  }
  check(finite, "random inputs give finite outputs");
}

// A plane seen head-on (tilt 0): the focal trades off against the depth, so
// the solver reports kFocalUnobservable and returns nothing; the same plane
// tilted by 10 degrees is solved.
void test_head_on_plane() {
  std::mt19937_64 rng(15);
  std::uniform_real_distribution<double> u(-2.0, 2.0);
  bool unobservable = true, tilted_solved = true;
  for (int run = 0; run < 100; ++run) {
    for (const double tilt_deg : {0.0, 10.0}) {
      const Eigen::Matrix3d tilt =
          Eigen::AngleAxisd(tilt_deg * M_PI / 180.0, Eigen::Vector3d::UnitX()).toRotationMatrix();
      const double focal = 800.0;
      const Eigen::Matrix3d Q = random_rotation(rng);
      Instance inst;
      inst.focal = focal;
      for (int i = 0; i < 4; ++i) {
        const Eigen::Vector3d Xc =
            tilt * Eigen::Vector3d(u(rng), u(rng), 0.0) + Eigen::Vector3d(0, 0, 6);
        inst.x[i] = focal * Xc.head<2>() / Xc(2);
        inst.X[i] = Q * Xc;
      }
      std::vector<CameraPoseFocal> sols;
      P35PStatus status;
      p35p::solve_p35p(inst.x, inst.X, P35POptions(), &sols, &status);
      if (tilt_deg == 0.0) {
        unobservable = unobservable && status == P35PStatus::kFocalUnobservable && sols.empty();
      } else {
        tilted_solved =
            tilted_solved && status == P35PStatus::kOk && best_focal_error(sols, focal) < 1e-8;
      }
    }
  }
  check(unobservable, "head-on plane: kFocalUnobservable, no solutions");
  check(tilted_solved, "plane tilted 10 degrees: solved to 1e-8");
}

}  // namespace

int main() {
  constexpr int kRuns = 4000;
  test_synthetic(false, HalfCoordinate::X, kRuns, 1);
  test_synthetic(true, HalfCoordinate::X, kRuns, 2);
  test_synthetic(false, HalfCoordinate::Y, kRuns, 3);
  test_synthetic(true, HalfCoordinate::Y, kRuns, 4);
  test_noise();
  test_common_world_z();
  test_degenerate_inputs();
  test_head_on_plane();
  std::printf(g_failures ? "%d check(s) FAILED\n" : "all checks passed\n", g_failures);
  return g_failures ? 1 : 0;
}
