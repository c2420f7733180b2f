// Thin nanobind layer: validates arrays, calls the native core, returns numpy
// arrays. Malformed input raises ValueError naming the problem.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <string>
#include <vector>

#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/pair.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include "p35p/p35p.h"
#include "p35p/pose_focal_ransac.h"

namespace nb = nanobind;
using namespace nb::literals;

namespace {

using InArray = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;
using OutArray = nb::ndarray<nb::numpy, double>;
using OutIndex = nb::ndarray<nb::numpy, std::int64_t>;
using OutBool = nb::ndarray<nb::numpy, bool>;

// A shape as "(d0, d1, ...)" (or "(d0,)"), for messages.
template <class Dim>
std::string shape_text(const Dim* dims, size_t ndim) {
  std::string s = "(";
  for (size_t i = 0; i < ndim; ++i) s += (i ? ", " : "") + std::to_string(dims[i]);
  return s + (ndim == 1 ? ",)" : ")");
}

// Checks that dims[0, ndim) match `shape`, where -1 = any length.
template <class Dim>
void check_shape(const Dim* dims, size_t ndim, const char* name,
                 std::initializer_list<long> shape) {
  bool ok = ndim == shape.size();
  size_t i = 0;
  for (long d : shape) {
    if (ok && d >= 0 && dims[i] != static_cast<Dim>(d)) ok = false;
    ++i;
  }
  if (!ok) {
    std::string want = "(";
    i = 0;
    for (long d : shape) want += (i++ ? ", " : "") + (d < 0 ? std::string("N") : std::to_string(d));
    throw nb::value_error(
        (std::string(name) + " must have shape " + want + "), got " + shape_text(dims, ndim))
            .c_str());
  }
}

void check_shape(const InArray& a, const char* name, std::initializer_list<long> shape) {
  check_shape(a.shape_ptr(), a.ndim(), name, shape);
}

void check_finite(const double* p, size_t n, const char* name) {
  for (size_t i = 0; i < n; ++i) {
    if (!std::isfinite(p[i])) {
      throw nb::value_error(
          (std::string(name) + " contains a non-finite value (NaN or inf)").c_str());
    }
  }
}

void check_finite(const InArray& a, const char* name) { check_finite(a.data(), a.size(), name); }

template <typename T, typename Out>
Out to_numpy(std::vector<T>&& values, std::initializer_list<size_t> shape) {
  auto* heap = new std::vector<T>(std::move(values));
  nb::capsule owner(heap, [](void* p) noexcept { delete static_cast<std::vector<T>*>(p); });
  return Out(heap->data(), shape.size(), shape.begin(), owner);
}

p35p::HalfCoordinate parse_half(const std::string& half) {
  if (half == "x") return p35p::HalfCoordinate::X;
  if (half == "y") return p35p::HalfCoordinate::Y;
  throw nb::value_error(("half must be 'x' or 'y', got '" + half + "'").c_str());
}

p35p::P35POptions make_solver_options(bool filter, double epsilon, const std::string& half) {
  if (!(epsilon > 0.0) || !std::isfinite(epsilon))
    throw nb::value_error("epsilon must be a positive finite number");
  p35p::P35POptions options;
  options.filter = filter;
  options.epsilon = epsilon;
  options.half = parse_half(half);
  return options;
}

// Solutions flattened as rows [R (9, row-major), t (3), focal, residual].
constexpr size_t kRow = 14;

void append_rows(const std::vector<p35p::CameraPoseFocal>& solutions, std::vector<double>* rows) {
  for (const auto& s : solutions) {
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) rows->push_back(s.R(r, c));
    for (int k = 0; k < 3; ++k) rows->push_back(s.t(k));
    rows->push_back(s.focal);
    rows->push_back(s.residual);
  }
}

void load_problem(const double* x2, const double* x3, double cx, double cy,
                  std::array<Eigen::Vector2d, 4>* x, std::array<Eigen::Vector3d, 4>* X) {
  for (int i = 0; i < 4; ++i) {
    (*x)[i] = Eigen::Vector2d(x2[2 * i] - cx, x2[2 * i + 1] - cy);
    (*X)[i] = Eigen::Vector3d(x3[3 * i], x3[3 * i + 1], x3[3 * i + 2]);
  }
}

// A C-contiguous float64 buffer of a Python object (a numpy array, usually).
class Float64Buffer {
 public:
  Float64Buffer() = default;
  Float64Buffer(const Float64Buffer&) = delete;
  Float64Buffer& operator=(const Float64Buffer&) = delete;
  ~Float64Buffer() { release(); }

  // False (and no Python error set) when obj exports no such buffer.
  bool acquire(nb::handle obj) {
    release();
    if (PyObject_GetBuffer(obj.ptr(), &view_, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
      PyErr_Clear();
      return false;
    }
    held_ = true;
    const char* f = view_.format;
    if (f && (*f == '<' || *f == '=' || *f == '@')) ++f;
    return view_.itemsize == 8 && f && f[0] == 'd' && f[1] == '\0';
  }
  const double* data() const { return static_cast<const double*>(view_.buf); }
  size_t size() const { return static_cast<size_t>(view_.len) / sizeof(double); }
  const Py_ssize_t* shape() const { return view_.shape; }
  size_t ndim() const { return static_cast<size_t>(view_.ndim); }

 private:
  void release() {
    if (held_) PyBuffer_Release(&view_);
    held_ = false;
  }
  Py_buffer view_{};
  bool held_ = false;
};

// p35p_sfm.geometry.<name>: the Python-side conversions with their error
// messages, for inputs off the fast path (lists, other dtypes, ...).
nb::object geometry_helper(const char* name) {
  return nb::module_::import_("p35p_sfm.geometry").attr(name);
}

// `obj` as a (rows, cols) float64 array in `buffer`; *holder keeps a
// converted copy alive. ValueError naming `name` for anything else.
void load_points(nb::handle obj, const char* name, long rows, long cols, Float64Buffer* buffer,
                 nb::object* holder) {
  if (!buffer->acquire(obj)) {
    *holder = geometry_helper("_as_float64")(obj, name);
    if (!buffer->acquire(*holder))
      throw nb::value_error((std::string(name) + " must be a numeric array").c_str());
  }
  check_shape(buffer->shape(), buffer->ndim(), name, {rows, cols});
  check_finite(buffer->data(), buffer->size(), name);
}

// (cx, cy) from a tuple of two numbers, else through the Python helper.
std::pair<double, double> load_principal_point(nb::handle obj) {
  if (PyTuple_Check(obj.ptr()) && PyTuple_GET_SIZE(obj.ptr()) == 2) {
    const double cx = PyFloat_AsDouble(PyTuple_GET_ITEM(obj.ptr(), 0));
    const double cy = PyFloat_AsDouble(PyTuple_GET_ITEM(obj.ptr(), 1));
    if (!PyErr_Occurred()) return {cx, cy};
    PyErr_Clear();
  }
  return nb::cast<std::pair<double, double>>(geometry_helper("_principal_point")(obj));
}

// One solve from Python, in one call: the arrays are read in place when they
// are C-contiguous float64 (numpy's default), converted otherwise.
std::pair<std::vector<p35p::CameraPoseFocal>, p35p::P35PStatus> solve_one_with_status(
    nb::handle points2D, nb::handle points3D, nb::handle principal_point, nb::handle filter,
    double epsilon, const std::string& half) {
  Float64Buffer x2, x3;
  nb::object holder2, holder3;
  load_points(points2D, "points2D", 4, 2, &x2, &holder2);
  load_points(points3D, "points3D", 4, 3, &x3, &holder3);
  const auto [cx, cy] = load_principal_point(principal_point);
  if (!std::isfinite(cx) || !std::isfinite(cy))
    throw nb::value_error("principal_point must be finite");
  const int filter_on = PyObject_IsTrue(filter.ptr());
  if (filter_on < 0) throw nb::python_error();
  const p35p::P35POptions options = make_solver_options(filter_on != 0, epsilon, half);
  std::array<Eigen::Vector2d, 4> x;
  std::array<Eigen::Vector3d, 4> X;
  load_problem(x2.data(), x3.data(), cx, cy, &x, &X);
  std::vector<p35p::CameraPoseFocal> solutions;
  p35p::P35PStatus status;
  p35p::solve_p35p(x, X, options, &solutions, &status);
  return {std::move(solutions), status};
}

std::vector<p35p::CameraPoseFocal> solve_one(nb::handle points2D, nb::handle points3D,
                                             nb::handle principal_point, nb::handle filter,
                                             double epsilon, const std::string& half) {
  return solve_one_with_status(points2D, points3D, principal_point, filter, epsilon, half).first;
}

template <int Rows, int Cols>
OutArray matrix_to_numpy(const Eigen::Matrix<double, Rows, Cols>& m) {
  std::vector<double> values;
  for (int r = 0; r < Rows; ++r)
    for (int c = 0; c < Cols; ++c) values.push_back(m(r, c));
  if (Cols == 1) return to_numpy<double, OutArray>(std::move(values), {size_t(Rows)});
  return to_numpy<double, OutArray>(std::move(values), {size_t(Rows), size_t(Cols)});
}

std::tuple<OutArray, OutIndex> solve_batch(const InArray& points2D, const InArray& points3D,
                                           double cx, double cy, bool filter, double epsilon,
                                           const std::string& half) {
  check_shape(points2D, "points2D", {-1, 4, 2});
  check_shape(points3D, "points3D", {-1, 4, 3});
  const size_t n = points2D.shape(0);
  if (n == 0) throw nb::value_error("points2D holds no problems (N = 0)");
  if (points3D.shape(0) != n) {
    throw nb::value_error(("points2D and points3D hold different numbers of problems: " +
                           std::to_string(n) + " vs " + std::to_string(points3D.shape(0)))
                              .c_str());
  }
  check_finite(points2D, "points2D");
  check_finite(points3D, "points3D");
  if (!std::isfinite(cx) || !std::isfinite(cy))
    throw nb::value_error("principal_point must be finite");
  const p35p::P35POptions options = make_solver_options(filter, epsilon, half);
  std::vector<double> rows;
  std::vector<std::int64_t> index;
  {
    nb::gil_scoped_release release;
    rows.reserve(n * kRow * 2);
    std::vector<p35p::CameraPoseFocal> solutions;
    std::array<Eigen::Vector2d, 4> x;
    std::array<Eigen::Vector3d, 4> X;
    for (size_t k = 0; k < n; ++k) {
      load_problem(points2D.data() + 8 * k, points3D.data() + 12 * k, cx, cy, &x, &X);
      p35p::solve_p35p(x, X, options, &solutions);
      append_rows(solutions, &rows);
      index.insert(index.end(), solutions.size(), static_cast<std::int64_t>(k));
    }
  }
  const size_t m = index.size();
  return {to_numpy<double, OutArray>(std::move(rows), {m, kRow}),
          to_numpy<std::int64_t, OutIndex>(std::move(index), {m})};
}

void raise_if_invalid(const p35p::RansacOptions& options) {
  const std::string problem = p35p::check_options(options);
  if (!problem.empty()) throw nb::value_error(problem.c_str());
}

// The estimate, or None when no model was found.
std::optional<p35p::PoseFocalEstimate> estimate(const InArray& points2D, const InArray& points3D,
                                                double cx, double cy,
                                                const p35p::RansacOptions& options) {
  check_shape(points2D, "points2D", {-1, 2});
  check_shape(points3D, "points3D", {-1, 3});
  const size_t n = points2D.shape(0);
  if (points3D.shape(0) != n) {
    throw nb::value_error(("points2D and points3D differ in length: " + std::to_string(n) + " vs " +
                           std::to_string(points3D.shape(0)))
                              .c_str());
  }
  if (n < 4)
    throw nb::value_error(
        ("at least 4 correspondences are needed, got " + std::to_string(n)).c_str());
  check_finite(points2D, "points2D");
  check_finite(points3D, "points3D");
  if (!std::isfinite(cx) || !std::isfinite(cy))
    throw nb::value_error("principal_point must be finite");
  raise_if_invalid(options);
  std::vector<Eigen::Vector2d> x(n);
  std::vector<Eigen::Vector3d> X(n);
  const double* p2 = points2D.data();
  const double* p3 = points3D.data();
  for (size_t i = 0; i < n; ++i) {
    x[i] = Eigen::Vector2d(p2[2 * i] - cx, p2[2 * i + 1] - cy);
    X[i] = Eigen::Vector3d(p3[3 * i], p3[3 * i + 1], p3[3 * i + 2]);
  }
  p35p::PoseFocalEstimate result;
  bool found;
  {
    nb::gil_scoped_release release;
    found = p35p::estimate_pose_focal(x, X, options, &result);
  }
  if (!found) return std::nullopt;
  return result;
}

OutBool mask_to_numpy(const std::vector<char>& mask) {
  auto* values = new bool[mask.size()];
  for (size_t i = 0; i < mask.size(); ++i) values[i] = mask[i] != 0;
  nb::capsule owner(values, [](void* p) noexcept { delete[] static_cast<bool*>(p); });
  return OutBool(values, {mask.size()}, owner);
}

}  // namespace

NB_MODULE(_core, m) {
  m.doc() = "Native core of p35p_sfm: the P3.5P minimal solver and the LO-RANSAC pose + focal "
            "estimator.\n\n"
            "Image points are in pixels; t and focal refer to image coordinates centred at the "
            "principal\n"
            "point. The Python API (p35p_sfm.geometry) wraps these with pycolmap types.";

  // The estimator's options: fields and defaults are those of the C++ struct
  // (p35p_sfm.geometry.RansacOptions reads its defaults from here).
  nb::class_<p35p::RansacOptions>(
      m, "RansacOptions",
      "Options of estimate_pose_focal (LO-RANSAC around P3.5P), with the defaults of the native "
      "p35p::RansacOptions. Nothing is checked on assignment: check() (and estimate_pose_focal) "
      "raise ValueError naming the first invalid field.")
      .def(nb::init<>(), "Options with the native defaults.")
      .def_rw("max_error", &p35p::RansacOptions::max_error,
              "Inlier threshold on the reprojection error, pixels (> 0, finite).")
      .def_rw("confidence", &p35p::RansacOptions::confidence,
              "Probability, in (0, 1), of having drawn at least one all-inlier sample when the "
              "adaptive termination stops the sampling.")
      .def_rw("min_iterations", &p35p::RansacOptions::min_iterations,
              "Samples drawn at least, whatever the adaptive termination says (>= 0).")
      .def_rw("max_iterations", &p35p::RansacOptions::max_iterations,
              "Samples drawn at most (>= 1 and >= min_iterations).")
      .def_rw("min_num_inliers", &p35p::RansacOptions::min_num_inliers,
              "Inliers (within max_error) a model needs; fewer and no model is returned (>= 4).")
      .def_rw("seed", &p35p::RansacOptions::seed,
              "Seed of the sampler (unsigned 64-bit): the same seed and input give the same "
              "result on every platform.")
      .def_rw("filter_epsilon", &p35p::RansacOptions::filter_epsilon,
              "P3.5P filter threshold, as a fraction of the focal: a candidate whose filtering "
              "coordinate misses by more than filter_epsilon * focal pixels is dropped (> 0).")
      .def_rw("local_optimization", &p35p::RansacOptions::local_optimization,
              "Refine each new best model by robust Levenberg-Marquardt on its inliers (LO).")
      .def_rw("final_refinement", &p35p::RansacOptions::final_refinement,
              "Refine the best model at the end on the points within "
              "refinement_error_factor * max_error.")
      .def_rw("refinement_error_factor", &p35p::RansacOptions::refinement_error_factor,
              "Multiple of max_error (dimensionless, >= 1) within which the final refinement "
              "fits points, with a robust loss of scale max_error: true inliers of noisy 3D "
              "points fall beyond max_error and still pin the focal. The returned inliers are "
              "those within max_error.")
      .def_rw("min_focal", &p35p::RansacOptions::min_focal,
              "Smallest plausible focal, pixels (>= 0; 0 = unbounded); hypotheses below are "
              "rejected before scoring.")
      .def_rw("max_focal", &p35p::RansacOptions::max_focal,
              "Largest plausible focal, pixels (> min_focal; inf = unbounded); hypotheses above "
              "are rejected before scoring.")
      .def_rw("focal_prior", &p35p::RansacOptions::focal_prior,
              "Prior focal, pixels (0 = no prior). When > 0 the refinements add the cost "
              "((f - focal_prior) / (focal_prior_sigma * focal_prior))^2.")
      .def_rw("focal_prior_sigma", &p35p::RansacOptions::focal_prior_sigma,
              "Standard deviation of the focal prior relative to focal_prior (dimensionless, "
              "> 0; 0.1 = 10 %).")
      .def("check", &raise_if_invalid, "Raise ValueError naming the first invalid option.");

  // The estimator's result (the principal point was subtracted before: t and
  // focal refer to centred image coordinates).
  nb::class_<p35p::PoseFocalEstimate>(
      m, "PoseFocalEstimate",
      "Result of estimate_pose_focal: the camera cam_from_world (R, t), its focal and the "
      "inliers within max_error.")
      .def_prop_ro(
          "R", [](const p35p::PoseFocalEstimate& e) { return matrix_to_numpy<3, 3>(e.camera.R); },
          nb::rv_policy::move, "(3, 3) rotation of cam_from_world.")
      .def_prop_ro(
          "t", [](const p35p::PoseFocalEstimate& e) { return matrix_to_numpy<3, 1>(e.camera.t); },
          nb::rv_policy::move, "(3,) translation of cam_from_world, world units.")
      .def_prop_ro(
          "focal", [](const p35p::PoseFocalEstimate& e) { return e.camera.focal; },
          "Focal length, pixels.")
      .def_prop_ro(
          "inlier_mask",
          [](const p35p::PoseFocalEstimate& e) { return mask_to_numpy(e.inlier_mask); },
          nb::rv_policy::move, "(N,) bool, one per correspondence: reprojection error < max_error.")
      .def_ro("num_inliers", &p35p::PoseFocalEstimate::num_inliers,
              "Number of True entries of inlier_mask.")
      .def_ro("num_iterations", &p35p::PoseFocalEstimate::num_iterations,
              "Samples drawn (including those skipped without solving).")
      .def_ro("num_hypotheses", &p35p::PoseFocalEstimate::num_hypotheses,
              "Models scored (after the P3.5P filter and the focal bounds).")
      .def(
          "__repr__",
          [](const p35p::PoseFocalEstimate& e) {
            char text[128];
            std::snprintf(text, sizeof text,
                          "PoseFocalEstimate(focal=%.6g, num_inliers=%d, num_iterations=%d)",
                          e.camera.focal, e.num_inliers, e.num_iterations);
            return std::string(text);
          },
          "The focal and the counts, in one line.");

  // One solution of a minimal problem; made in C++ so a single solve costs one call.
  nb::class_<p35p::CameraPoseFocal>(
      m, "P35PSolution",
      "One camera from the P3.5P solver: cam_from_world (R, t), focal and the error of the "
      "filtering coordinate.")
      .def_prop_ro(
          "R", [](const p35p::CameraPoseFocal& s) { return matrix_to_numpy<3, 3>(s.R); },
          nb::rv_policy::move, "(3, 3) rotation of cam_from_world.")
      .def_prop_ro(
          "t", [](const p35p::CameraPoseFocal& s) { return matrix_to_numpy<3, 1>(s.t); },
          nb::rv_policy::move, "(3,) translation of cam_from_world, world units.")
      .def_ro("focal", &p35p::CameraPoseFocal::focal, "Focal length, pixels.")
      .def_ro("residual", &p35p::CameraPoseFocal::residual,
              "Error (pixels) of the coordinate not used to solve (the filtering coordinate).")
      .def(
          "__repr__",
          [](const p35p::CameraPoseFocal& s) {
            char text[96];
            std::snprintf(text, sizeof text, "P35PSolution(focal=%.6g, residual=%.3g)", s.focal,
                          s.residual);
            return std::string(text);
          },
          "The focal and the residual, in one line.");

  nb::enum_<p35p::P35PStatus>(m, "P35PStatus", "How a P3.5P solve ended.")
      .value("ok", p35p::P35PStatus::kOk,
             "Solved (the solution list may still be empty after filtering).")
      .value("non_finite", p35p::P35PStatus::kNonFinite, "NaN or inf in the input.")
      .value("degenerate", p35p::P35PStatus::kDegenerate,
             "Collinear or repeated points: the pose is not determined.")
      .value("template_failed", p35p::P35PStatus::kTemplateFailed,
             "The elimination template stayed rank-deficient, even after the auxiliary rotation.")
      .value("focal_unobservable", p35p::P35PStatus::kFocalUnobservable,
             "Coplanar points seen (nearly) head-on: the focal is not determined; no solutions.");

  // Static: nanobind keeps the pointer of a docstring.
  static const std::string solve_args =
      "points2D: (4, 2) image points, pixels. points3D: (4, 3) world points. principal_point: "
      "(cx, cy), pixels. filter: drop candidates whose filtering coordinate misses by more than "
      "epsilon * focal pixels, or with a point behind the camera. half: 'x' or 'y', the "
      "coordinate of the 4th image point used to solve (the other one filters).";
  static const std::string solve_with_status_doc =
      "Solve one P3.5P problem; (solutions, P35PStatus).\n\n" + solve_args;
  static const std::string solve_doc =
      "Solve one P3.5P problem; the solutions as P35PSolution objects.\n\n" + solve_args;
  m.def("solve_p35p_with_status", &solve_one_with_status, "points2D"_a.none(), "points3D"_a.none(),
        "principal_point"_a.none(), "filter"_a.none(), "epsilon"_a, "half"_a,
        solve_with_status_doc.c_str());
  m.def("solve_p35p", &solve_one, "points2D"_a.none(), "points3D"_a.none(),
        "principal_point"_a.none(), "filter"_a.none(), "epsilon"_a, "half"_a, solve_doc.c_str());
  m.def("solve_p35p_batch", &solve_batch, "points2D"_a, "points3D"_a, "cx"_a, "cy"_a, "filter"_a,
        "epsilon"_a, "half"_a,
        "Solve N problems in one call: points2D (N, 4, 2) pixels, points3D (N, 4, 3), the "
        "principal point (cx, cy) common to all, pixels. Returns (rows, index): rows (M, 14) = "
        "[R row-major (9), t (3), focal, residual] per solution, index (M,) the problem of each.");
  m.def("estimate_pose_focal", &estimate, "points2D"_a, "points3D"_a, "cx"_a, "cy"_a, "options"_a,
        "LO-RANSAC pose + focal from N >= 4 matches: points2D (N, 2) pixels, points3D (N, 3), "
        "the principal point (cx, cy), pixels, and RansacOptions. A PoseFocalEstimate, or None "
        "when no model was found; ValueError on malformed input or invalid options.");
}
