// Benchmarks of the native core. One function per benchmark; `--quick` runs a
// short smoke version (used by ctest).
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <random>
#include <vector>

#include <Eigen/Geometry>

#include "p35p/p35p.h"
#include "p35p/pose_focal_ransac.h"

namespace {

struct Sample {
  std::array<Eigen::Vector2d, 4> x;
  std::array<Eigen::Vector3d, 4> X;
};

Eigen::Matrix3d random_rotation(std::mt19937_64& rng) {
  std::normal_distribution<double> n(0.0, 1.0);
  return Eigen::Quaterniond(n(rng), n(rng), n(rng), n(rng)).normalized().toRotationMatrix();
}

// Paper Sec. 5.2 data: camera-frame points in [-2,2]x[-2,2]x[4,8] (coplanar:
// common z, plane rotated about its centroid), f in [200, 2000], random
// similarity to the world.
std::vector<Sample> make_samples(int count, bool coplanar, std::uint64_t seed) {
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> u(-2.0, 2.0), z(4.0, 8.0), f(200.0, 2000.0), s(0.5, 2.0);
  std::normal_distribution<double> n(0.0, 1.0);
  std::vector<Sample> out(count);
  for (Sample& smp : out) {
    std::array<Eigen::Vector3d, 4> Xc;
    const double z0 = z(rng);
    for (auto& p : Xc) p = Eigen::Vector3d(u(rng), u(rng), coplanar ? z0 : z(rng));
    if (coplanar) {
      const Eigen::Vector3d c = (Xc[0] + Xc[1] + Xc[2] + Xc[3]) / 4.0;
      const Eigen::Matrix3d Q = random_rotation(rng);
      for (auto& p : Xc) p = Q * (p - c) + c;
    }
    const double focal = f(rng);
    const Eigen::Matrix3d Q = random_rotation(rng);
    const double scale = s(rng);
    const Eigen::Vector3d b(n(rng), n(rng), n(rng));
    for (int i = 0; i < 4; ++i) {
      smp.x[i] = focal * Xc[i].head<2>() / Xc[i](2);
      smp.X[i] = scale * (Q * Xc[i]) + b;
    }
  }
  return out;
}

// Time per solve_p35p call, per pass through the samples: the median and the
// fastest of `repeats` passes (the latter is the figure least disturbed by
// other load on a shared machine).
void bench_solve_p35p(const char* name, bool coplanar, bool filter, int count, int repeats) {
  const std::vector<Sample> samples = make_samples(count, coplanar, coplanar ? 2 : 1);
  p35p::P35POptions options;
  options.filter = filter;
  std::vector<p35p::CameraPoseFocal> solutions;
  solutions.reserve(10);
  long total_solutions = 0;
  std::vector<double> pass_ns;
  for (int r = 0; r < repeats; ++r) {
    const auto start = std::chrono::steady_clock::now();
    for (const Sample& s : samples) {
      total_solutions += p35p::solve_p35p(s.x, s.X, options, &solutions);
    }
    const auto stop = std::chrono::steady_clock::now();
    pass_ns.push_back(std::chrono::duration<double, std::nano>(stop - start).count() / count);
  }
  std::sort(pass_ns.begin(), pass_ns.end());
  std::printf("solve_p35p %-9s %-10s: %6.0f ns/solve median, %6.0f fastest pass, "
              "%.3f solutions/solve\n",
              name, filter ? "filtered" : "unfiltered", pass_ns[pass_ns.size() / 2], pass_ns[0],
              total_solutions / (static_cast<double>(count) * repeats));
}

// ---- Estimator (LO-RANSAC around P3.5P) ------------------------------------
// Median time per estimate_pose_focal on N = 100 matches, 30 % outliers,
// sigma = 1 px (1920x1080 image, 30-90 degree horizontal FOV, general scene),
// default options (docs/benchmarks.md compares it with pycolmap's
// estimate_and_refine_absolute_pose).
void bench_estimator(bool quick) {
  const int trials = quick ? 20 : 400;
  std::mt19937_64 rng(11);
  std::uniform_real_distribution<double> u01(0.0, 1.0);
  std::normal_distribution<double> n01(0.0, 1.0);
  std::vector<double> ms;
  long iterations = 0, hypotheses = 0;
  int accurate = 0;
  for (int k = 0; k < trials; ++k) {
    const double focal =
        960.0 / std::tan(0.5 * (30.0 + 60.0 * u01(rng)) * 3.14159265358979 / 180.0);
    const Eigen::Matrix3d R = random_rotation(rng);
    const Eigen::Vector3d t(n01(rng), n01(rng), n01(rng));
    const double depth = 5.0 + 15.0 * u01(rng);
    std::vector<Eigen::Vector2d> x(100);
    std::vector<Eigen::Vector3d> X(100);
    for (int i = 0; i < 100; ++i) {
      const Eigen::Vector3d ray((2.0 * u01(rng) - 1.0) * 960.0 / focal,
                                (2.0 * u01(rng) - 1.0) * 540.0 / focal, 1.0);
      const Eigen::Vector3d p = depth * (0.5 + u01(rng)) * ray;
      X[i] = R.transpose() * (p - t);
      x[i] = focal * p.head<2>() / p.z() + Eigen::Vector2d(n01(rng), n01(rng));
      if (i < 30)
        x[i] = Eigen::Vector2d((2.0 * u01(rng) - 1.0) * 960.0, (2.0 * u01(rng) - 1.0) * 540.0);
    }
    p35p::RansacOptions options;
    options.seed = k;
    p35p::PoseFocalEstimate est;
    const auto start = std::chrono::steady_clock::now();
    const bool ok = p35p::estimate_pose_focal(x, X, options, &est);
    const auto stop = std::chrono::steady_clock::now();
    ms.push_back(std::chrono::duration<double, std::milli>(stop - start).count());
    iterations += est.num_iterations;
    hypotheses += est.num_hypotheses;
    if (ok && std::abs(est.camera.focal / focal - 1.0) < 0.01) ++accurate;
  }
  std::sort(ms.begin(), ms.end());
  std::printf("estimate_pose_focal N=100 30%% outliers 1 px: median %.3f ms, p90 %.3f ms, "
              "%.1f iterations, %.1f hypotheses, focal within 1%% in %d/%d\n",
              ms[ms.size() / 2], ms[ms.size() * 9 / 10], double(iterations) / trials,
              double(hypotheses) / trials, accurate, trials);
}
}  // namespace

int main(int argc, char** argv) {
  // --solves N [general|coplanar]: only the filtered solver benchmarks (or
  // the one named), one pass over N samples each (for instruction counts
  // under callgrind).
  if (argc > 2 && std::strcmp(argv[1], "--solves") == 0) {
    const int n = std::max(1, std::atoi(argv[2]));
    const char* only = argc > 3 ? argv[3] : "";
    if (*only && std::strcmp(only, "general") != 0 && std::strcmp(only, "coplanar") != 0) {
      std::fprintf(stderr, "bench_native: --solves N takes general or coplanar, not %s\n", only);
      return 2;
    }
    if (std::strcmp(only, "coplanar") != 0) bench_solve_p35p("general", false, true, n, 1);
    if (std::strcmp(only, "general") != 0) bench_solve_p35p("coplanar", true, true, n, 1);
    return 0;
  }
  const bool quick = argc > 1 && std::strcmp(argv[1], "--quick") == 0;
  const int count = quick ? 200 : 1000;
  const int repeats = quick ? 3 : 40;
  for (bool filter : {true, false}) {
    bench_solve_p35p("general", false, filter, count, repeats);
    bench_solve_p35p("coplanar", true, filter, count, repeats);
  }
  bench_estimator(quick);
  return 0;
}
