// Tests of the root finder of the P3.5P solver (src/math/sturm.h) on monic
// degree-10 polynomials with known roots. Plain main: exit code != 0 on
// failure.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

#include "math/sturm.h"

namespace {

int g_failures = 0;

void check(bool ok, const char* what) {
  std::printf("  [%s] %s\n", ok ? "ok" : "FAIL", what);
  if (!ok) ++g_failures;
}

// Coefficients (ascending) of prod (x - r_i) * prod (x^2 + q_j), degree 10.
std::vector<double> monic(const std::vector<double>& real_roots,
                          const std::vector<double>& positive_q) {
  std::vector<double> c = {1.0};
  const auto multiply = [&c](const std::vector<double>& f) {
    std::vector<double> out(c.size() + f.size() - 1, 0.0);
    for (size_t i = 0; i < c.size(); ++i)
      for (size_t j = 0; j < f.size(); ++j) out[i + j] += c[i] * f[j];
    c = out;
  };
  for (double r : real_roots) multiply({-r, 1.0});
  for (double q : positive_q) multiply({q, 0.0, 1.0});
  return c;
}

// Whether the roots found match `expected` (any order) to a relative `tolerance`.
bool same_roots(const std::vector<double>& c, std::vector<double> expected, double tolerance) {
  double roots[10];
  const int n = p35p::math::real_roots_degree10(c.data(), roots);
  if (n != static_cast<int>(expected.size())) return false;
  std::vector<double> found(roots, roots + n);
  std::sort(found.begin(), found.end());
  std::sort(expected.begin(), expected.end());
  for (int i = 0; i < n; ++i) {
    if (!(std::abs(found[i] - expected[i]) <= tolerance * std::max(1.0, std::abs(expected[i]))))
      return false;
  }
  return true;
}

void test_known_roots() {
  check(same_roots(monic({-4.5, -3, -2, -1, 0.5, 1, 2, 3, 4, 5}, {}),
                   {-4.5, -3, -2, -1, 0.5, 1, 2, 3, 4, 5}, 1e-9),
        "ten real roots");
  check(same_roots(monic({-0.7, 0.2, 1.3, 2.9}, {1.0, 0.5, 2.0}), {-0.7, 0.2, 1.3, 2.9}, 1e-10),
        "four real roots, three complex pairs");
  check(same_roots(monic({}, {1.0, 2.0, 3.0, 4.0, 5.0}), {}, 0.0), "no real root");
  check(same_roots(monic({-1e3, 1e-3, 7.0, 2e4}, {1.0, 9.0, 0.25}), {-1e3, 1e-3, 7.0, 2e4}, 1e-9),
        "roots over seven orders of magnitude");
  // A double root ends the general Sturm chain early: the fallback chain reports it once.
  check(same_roots(monic({-2, 1, 1, 3}, {1.0, 2.0, 3.0}), {-2, 1, 3}, 1e-6),
        "a double root counts once");
}

void test_random_polynomials() {
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(-5.0, 5.0), q(0.1, 4.0);
  int counted = 0, count_right = 0, separated = 0, accurate = 0;
  for (int t = 0; t < 2000; ++t) {
    const int num_real = 2 * (t % 6);  // 0, 2, ..., 10
    std::vector<double> real, pairs;
    for (int i = 0; i < num_real; ++i) real.push_back(u(rng));
    for (int i = num_real; i < 10; i += 2) pairs.push_back(q(rng));
    std::sort(real.begin(), real.end());
    double gap = 10.0;
    for (int i = 1; i < num_real; ++i) gap = std::min(gap, real[i] - real[i - 1]);
    const std::vector<double> c = monic(real, pairs);
    // Close roots are ill-conditioned in the coefficients: only their number is
    // sure; well separated ones must come out accurate (the solver polishes the
    // rest on its own equations).
    if (gap > 1e-3) {
      ++counted;
      count_right += same_roots(c, real, 1e-3);
    }
    if (gap > 0.05) {
      ++separated;
      accurate += same_roots(c, real, 1e-8);
    }
  }
  check(count_right == counted,
        "random polynomials: every root at least 1e-3 from the next is found");
  check(accurate == separated,
        "random polynomials: roots at least 0.05 apart are accurate to 1e-8");
}

}  // namespace

int main() {
  test_known_roots();
  test_random_polynomials();
  std::printf(g_failures ? "%d check(s) FAILED\n" : "all checks passed\n", g_failures);
  return g_failures ? 1 : 0;
}
