// A vector of kLanes doubles (GCC/Clang vector extension) and the few
// operations the solver needs on it, with twins on plain doubles so that code
// templated on the value type serves one value (double) or kLanes values
// (Lanes) alike. Evaluating several independent values side by side,
// branch-free, lets their long dependent chains of multiply-adds overlap.
// Internal to the native core.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

namespace p35p {
namespace math {

constexpr int kLanes = 4;
// Split by the compiler into the CPU's vector registers (one AVX2 register, or
// two SSE2 ones on baseline x86-64).
typedef double Lanes __attribute__((vector_size(8 * kLanes)));
typedef std::int64_t LaneMask __attribute__((vector_size(8 * kLanes)));  // -1 / 0 per lane
typedef std::uint64_t LaneBits __attribute__((vector_size(8 * kLanes)));

// m: -1 / 0 per lane (a comparison's result). The vector conditional becomes
// one blend instruction where the CPU has it (three bitwise ones otherwise).
inline Lanes select(LaneMask m, Lanes a, Lanes b) { return m ? a : b; }
inline Lanes abs(Lanes v) {
  return (Lanes)((LaneMask)v & std::numeric_limits<std::int64_t>::max());
}
inline Lanes copysign(Lanes magnitude, Lanes sign) {
  const LaneMask bit = (LaneMask)sign & std::numeric_limits<std::int64_t>::min();
  return (Lanes)(((LaneMask)magnitude & std::numeric_limits<std::int64_t>::max()) | bit);
}
// 1 where the signs of u and v differ (sign bits: +-0 count by their sign).
inline LaneMask sign_differs(Lanes u, Lanes v) {
  return (LaneMask)(((LaneBits)u ^ (LaneBits)v) >> 63);
}
inline Lanes sqrt(Lanes v) {
  Lanes r;
  for (int l = 0; l < kLanes; ++l) r[l] = std::sqrt(v[l]);
  return r;
}
inline bool all(LaneMask m) {
  std::int64_t acc = -1;
  for (int l = 0; l < kLanes; ++l) acc &= m[l];
  return acc != 0;
}
inline bool any(LaneMask m) {
  std::int64_t acc = 0;
  for (int l = 0; l < kLanes; ++l) acc |= m[l];
  return acc != 0;
}
inline Lanes max(Lanes a, Lanes b) { return select(a > b, a, b); }

// The same operations on plain doubles.
inline double select(bool m, double a, double b) { return m ? a : b; }
inline double abs(double v) { return std::abs(v); }
inline double sqrt(double v) { return std::sqrt(v); }
inline double max(double a, double b) { return std::max(a, b); }

template <class T>
using MaskOf = decltype(T{} > 0.0);  // bool or LaneMask

// Finite (not NaN, not +-inf), per lane.
template <class T>
MaskOf<T> finite(T v) {
  return (v - v) == 0.0;
}

}  // namespace math
}  // namespace p35p
