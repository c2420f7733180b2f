// Evaluation of univariate polynomials given by their coefficients in
// ascending order (c[0] + c[1] x + ...). Internal to the native core.
#pragma once

namespace p35p {
namespace math {

// Horner's scheme for a degree known only at run time.
inline double horner(const double* c, int degree, double x) {
  double v = c[degree];
  for (int i = degree - 1; i >= 0; --i) v = v * x + c[i];
  return v;
}

// Horner's scheme for a compile-time degree (unrolled); T is double or Lanes.
template <int kDegree, class T>
T horner_fixed(const double* c, T x) {
  T v = c[kDegree] + 0.0 * x;
  for (int i = kDegree - 1; i >= 0; --i) v = v * x + c[i];
  return v;
}

}  // namespace math
}  // namespace p35p
