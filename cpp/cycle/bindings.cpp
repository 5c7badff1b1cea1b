// planner._cycle: the compiled step, called as `Cycle(...).step(CycleInput) -> CycleOutput`.
//
// The input is read straight off planner.cycle.CycleInput (its attributes, numpy arrays), the
// step runs, and the output is an object with CycleOutput's attributes whose
// arrays are read-only views of its own memory: one call, no copies but the rows' offsets.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include <cmath>
#include <stdexcept>

#include "cycle.hpp"

namespace nb = nanobind;
using namespace nb::literals;

namespace armm {
namespace {

template <typename T>
using Array = nb::ndarray<const T, nb::c_contig, nb::device::cpu>;

// A float64 array of `size` values from a numpy array (or anything numpy.asarray takes).
Array<double> doubles(nb::handle value, const char* name, size_t size) {
  Array<double> array;
  if (!nb::try_cast(value, array)) {
    nb::object converted = nb::module_::import_("numpy").attr("ascontiguousarray")(value, "dtype"_a = "float64");
    array = nb::cast<Array<double>>(converted);
  }
  if (array.size() != size) {
    throw nb::value_error((std::string(name) + ": " + std::to_string(size) + " values expected, got " +
                           std::to_string(array.size()))
                              .c_str());
  }
  return array;
}

Array<double> rows_of_width(nb::handle value, const char* name, size_t width) {
  Array<double> array;
  if (!nb::try_cast(value, array)) {
    nb::object converted = nb::module_::import_("numpy").attr("ascontiguousarray")(value, "dtype"_a = "float64");
    array = nb::cast<Array<double>>(converted);
  }
  if (array.size() != 0 && (array.ndim() != 2 || array.shape(1) != width)) {
    throw nb::value_error((std::string(name) + ": rows of " + std::to_string(width) + " values expected").c_str());
  }
  return array;
}

Array<double> rows_of(nb::handle value, const char* name) { return rows_of_width(value, name, row::WIDTH); }

template <int N>
Eigen::Matrix<double, N, 1> vec(const Array<double>& a) {
  Eigen::Matrix<double, N, 1> out;
  for (int i = 0; i < N; ++i) out[i] = a.data()[i];
  return out;
}

Mat4 mat4(nb::handle value, const char* name) {
  const Array<double> a = doubles(value, name, 16);
  Mat4 out;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) out(r, c) = a.data()[4 * r + c];
  return out;
}

Vec6 vec6(nb::handle value, const char* name) { return vec<6>(doubles(value, name, 6)); }

// One of the step's input arrays, read through the buffer protocol (a numpy array's own memory,
// C-contiguous, of the expected type): per step this costs a fraction of a general ndarray
// conversion. Anything else is converted by numpy.ascontiguousarray first, and kept alive here.
class Buffer {
 public:
  Buffer(nb::handle value, const char* name, char format, size_t items, size_t width = 0) {
    if (!take(value.ptr(), format)) {
      converted_ = nb::module_::import_("numpy").attr("ascontiguousarray")(
          value, "dtype"_a = format == 'd' ? "float64" : "int8");
      if (!take(converted_.ptr(), format)) throw nb::value_error((std::string(name) + ": not an array").c_str());
    }
    const size_t count = static_cast<size_t>(view_.len / view_.itemsize);
    if (width == 1) {  // any number of values
      rows_ = count;
    } else if (width > 1) {  // rows of `width` values, or none
      if (count % width != 0 || (count > 0 && (view_.ndim != 2 || view_.shape[1] != static_cast<Py_ssize_t>(width)))) {
        throw nb::value_error((std::string(name) + ": rows of " + std::to_string(width) + " values expected").c_str());
      }
      rows_ = count / width;
    } else if (count != items) {
      throw nb::value_error((std::string(name) + ": " + std::to_string(items) + " values expected, got " +
                             std::to_string(count)).c_str());
    }
  }
  ~Buffer() {
    if (held_) PyBuffer_Release(&view_);
  }
  Buffer(const Buffer&) = delete;
  Buffer& operator=(const Buffer&) = delete;

  template <typename T>
  const T* data() const { return static_cast<const T*>(view_.buf); }
  size_t rows() const { return rows_; }
  size_t size() const { return static_cast<size_t>(view_.len / view_.itemsize); }

 private:
  bool take(PyObject* object, char format) {
    if (PyObject_GetBuffer(object, &view_, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
      PyErr_Clear();
      return false;
    }
    held_ = true;
    const char* f = view_.format ? view_.format : "B";
    if (*f == '<' || *f == '=' || *f == '@') ++f;  // (native byte order)
    if (f[0] == format && f[1] == '\0') return true;
    PyBuffer_Release(&view_);
    held_ = false;
    return false;
  }

  Py_buffer view_{};
  bool held_ = false;
  size_t rows_ = 0;
  nb::object converted_;
};

// The attribute names of CycleInput, made once.
struct Names {
  nb::object phase, q, qd, dt, hold, slowing, qd_prev, latency_s, p_g, R_g, max_speed, obstacles, others, turns,
      stamp_ns, parts_before, parts_before_ns;
  Names()
      : phase(nb::str("phase")), q(nb::str("q")), qd(nb::str("qd")), dt(nb::str("dt")), hold(nb::str("hold")),
        slowing(nb::str("slowing")), qd_prev(nb::str("qd_prev")), latency_s(nb::str("latency_s")),
        p_g(nb::str("p_g")), R_g(nb::str("R_g")), max_speed(nb::str("max_speed")), obstacles(nb::str("obstacles")),
        others(nb::str("others")), turns(nb::str("turns")), stamp_ns(nb::str("stamp_ns")),
        parts_before(nb::str("parts_before")), parts_before_ns(nb::str("parts_before_ns")) {}
};

class CompiledCycle {
 public:
  explicit CompiledCycle(const Description& d) : cycle_(d) {}

  Output* step(nb::handle inp) {
    static const Names* names = new Names();  // never freed: the module lives as long as the process
    Input in;
    in.phase = nb::cast<int>(inp.attr(names->phase));
    const Buffer q(inp.attr(names->q), "q", 'd', 6), qd(inp.attr(names->qd), "qd", 'd', 6),
        qd_prev(inp.attr(names->qd_prev), "qd_prev", 'd', 6);
    for (int i = 0; i < 6; ++i) {
      in.q[i] = q.data<double>()[i];
      in.qd[i] = qd.data<double>()[i];
      in.qd_prev[i] = qd_prev.data<double>()[i];
    }
    in.dt = nb::cast<double>(inp.attr(names->dt));
    in.hold = nb::cast<double>(inp.attr(names->hold));
    in.slowing = nb::cast<double>(inp.attr(names->slowing));
    in.latency_s = nb::cast<double>(inp.attr(names->latency_s));
    if (in.phase == TRACK) {
      const Buffer p_g(inp.attr(names->p_g), "p_g", 'd', 3), R(inp.attr(names->R_g), "R_g", 'd', 9);
      for (int i = 0; i < 3; ++i) in.p_g[i] = p_g.data<double>()[i];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) in.R_g(r, c) = R.data<double>()[3 * r + c];
      in.max_speed = nb::cast<double>(inp.attr(names->max_speed));
    }
    const Buffer obstacles(inp.attr(names->obstacles), "obstacles", 'd', 0, row::WIDTH);
    const Buffer others(inp.attr(names->others), "others", 'd', 0, row::WIDTH);
    in.obstacles = obstacles.data<double>();
    in.n_obstacles = static_cast<int>(obstacles.rows());
    in.others = others.data<double>();
    in.n_others = static_cast<int>(others.rows());
    const Buffer turns(inp.attr(names->turns), "turns", 'b', 0, 1);
    in.turns = turns.data<int8_t>();
    in.n_turns = static_cast<int>(turns.size());
    in.stamp_ns = nb::cast<int64_t>(inp.attr(names->stamp_ns));
    in.parts_before_ns = nb::cast<int64_t>(inp.attr(names->parts_before_ns));
    const Buffer before(inp.attr(names->parts_before), "parts_before", 'd', 0, 12);
    if (before.rows() != 0) {
      if (before.rows() != cycle_.description().parts.size()) throw nb::value_error("parts_before: one row a part");
      in.parts_before = before.data<double>();
    }
    if (in.phase < PLACE || in.phase > RETREAT) throw nb::value_error("phase: one of 0 (place) … 3 (retreat)");
    // (The GIL is kept: the step takes tens of µs, and a loop that let it go could wait up to the
    // interpreter's switch interval, 5 ms, to take it back from another thread.)
    auto out = std::make_unique<Output>();
    cycle_.step(in, *out);
    return out.release();
  }

 private:
  Cycle cycle_;
};

template <typename T>
nb::ndarray<nb::numpy, const T> view(nb::handle owner, const T* data, std::initializer_list<size_t> shape) {
  return nb::ndarray<nb::numpy, const T>(data, shape, owner);
}

Description description_of(nb::dict spec) {
  Description d;
  auto floats = [&](const char* key, size_t n) { return doubles(spec[key], key, n); };
  const Array<double> dh_d = floats("d", 6), dh_a = floats("a", 6), dh_alpha = floats("alpha", 6);
  for (int i = 0; i < 6; ++i) {
    d.d[i] = dh_d.data()[i];
    d.a[i] = dh_a.data()[i];
    d.alpha[i] = dh_alpha.data()[i];
  }
  d.base = mat4(spec["base"], "base");
  d.tool = mat4(spec["tool"], "tool");
  d.q_lower = vec6(spec["q_lower"], "q_lower");
  d.q_upper = vec6(spec["q_upper"], "q_upper");
  d.velocity = vec6(spec["velocity"], "velocity");
  d.acceleration = vec6(spec["acceleration"], "acceleration");
  d.lower = vec6(spec["lower"], "lower");
  d.upper = vec6(spec["upper"], "upper");
  for (nb::handle part : nb::cast<nb::list>(spec["parts"])) {
    nb::dict p = nb::cast<nb::dict>(part);
    PartSpec s;
    s.name = nb::cast<std::string>(p["name"]);
    s.link = nb::cast<int>(p["link"]);
    s.local = mat4(p["local"], "local");
    s.kind = nb::cast<int>(p["kind"]);
    s.size = vec<3>(doubles(p["size"], "size", 3));
    s.radius = nb::cast<double>(p["radius"]);
    s.half_length = nb::cast<double>(p["half_length"]);
    s.bound_radius = nb::cast<double>(p["bound_radius"]);
    s.end_effector = nb::cast<bool>(p["end_effector"]);
    if (s.link < 1 || s.link > 6) throw nb::value_error("a part's link is a joint 1..6");
    d.parts.push_back(s);
  }
  auto scalar = [&](const char* key) { return nb::cast<double>(spec[key]); };
  d.K_a = scalar("K_a");
  d.r_g = scalar("r_g");
  d.K_omega = scalar("K_omega");
  d.omega_max = scalar("omega_max");
  d.v_tcp_max = scalar("v_tcp_max");
  d.sigma_0 = scalar("sigma_0");
  d.lambda_max = scalar("lambda_max");
  d.reached_position = scalar("reached_position");
  d.reached_angle = scalar("reached_angle");
  d.r_c = scalar("r_c");
  d.K_n = scalar("K_n");
  d.K_t = scalar("K_t");
  d.r1 = scalar("r1");
  d.r2 = scalar("r2");
  d.rows_within = scalar("rows_within");
  d.v_approach_max = scalar("v_approach_max");
  d.v_recover = scalar("v_recover");
  d.max_rows = nb::cast<int>(spec["max_rows"]);
  d.orientation_weight = scalar("orientation_weight");
  d.epsilon = scalar("epsilon");
  return d;
}

}  // namespace
}  // namespace armm

NB_MODULE(_cycle, m) {
  using namespace armm;
  m.doc() = "The arm's control cycle, compiled (planner/cycle.py is its reference).";
  // An arm's step lives as long as its process; the interpreter's exit may find one still held
  // (by a module's global, a reference cycle not yet collected): not a leak worth a report.
  nb::set_leak_warnings(false);
  m.attr("ROW") = row::WIDTH;

  nb::class_<Output>(m, "CycleOutput")
      .def_ro("phase", &Output::phase)
      .def_ro("position_error", &Output::position_error)
      .def_ro("angle_error", &Output::angle_error)
      .def_ro("reached", &Output::reached)
      .def_ro("min_distance", &Output::min_distance)
      .def_ro("closest", &Output::closest)
      .def_ro("rows", &Output::rows)
      .def_ro("active_rows", &Output::active_rows)
      .def_ro("qp_ok", &Output::qp_ok)
      .def_ro("qp_status", &Output::qp_status)
      .def_ro("qp_iterations", &Output::qp_iterations)
      .def_ro("hand_distance", &Output::hand_distance)
      .def_ro("lost_obstacle", &Output::lost_obstacle)
      .def_ro("lost_gap", &Output::lost_gap)
      .def_prop_ro("pair_count", [](const Output& o) { return o.pair_part.size(); })
      .def_prop_ro("qd", [](nb::handle self) { return view(self, nb::cast<Output&>(self).qd.data(), {6}); })
      .def_prop_ro("v_a", [](nb::handle self) { return view(self, nb::cast<Output&>(self).v_a.data(), {3}); })
      .def_prop_ro("v_r", [](nb::handle self) { return view(self, nb::cast<Output&>(self).v_r.data(), {3}); })
      .def_prop_ro("v_e", [](nb::handle self) { return view(self, nb::cast<Output&>(self).v_e.data(), {3}); })
      .def_prop_ro("omega", [](nb::handle self) { return view(self, nb::cast<Output&>(self).omega.data(), {3}); })
      .def_prop_ro("lower", [](nb::handle self) { return view(self, nb::cast<Output&>(self).lower.data(), {6}); })
      .def_prop_ro("upper", [](nb::handle self) { return view(self, nb::cast<Output&>(self).upper.data(), {6}); })
      .def_prop_ro("pair_part",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.pair_part.data(), {o.pair_part.size()});
                   })
      .def_prop_ro("pair_obstacle",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.pair_obstacle.data(), {o.pair_obstacle.size()});
                   })
      .def_prop_ro("pair_values",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.pair_values.data(), {o.pair_values.size() / 10, 10});
                   })
      .def_prop_ro("A",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.A.data(), {o.A.size() / 6, 6});
                   })
      .def_prop_ro("b",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.b.data(), {o.b.size()});
                   })
      .def_prop_ro("turns",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.turns.data(), {o.turns.size()});
                   })
      .def_prop_ro("parts",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.parts.data(), {o.parts.size() / 12, 12});
                   })
      .def_prop_ro("part_velocities",
                   [](nb::handle self) {
                     const Output& o = nb::cast<Output&>(self);
                     return view(self, o.part_velocities.data(), {o.part_velocities.size() / 3, 3});
                   })
      .def_prop_ro("tcp",
                   [](nb::handle self) {
                     // Eigen's 4×4 is column-major: a row-major copy kept beside it
                     Output& o = nb::cast<Output&>(self);
                     return nb::ndarray<nb::numpy, const double, nb::shape<4, 4>, nb::f_contig>(o.tcp.data(), {4, 4},
                                                                                                 self);
                   })
      .def_prop_ro("joints",
                   [](nb::handle self) { return view(self, nb::cast<Output&>(self).joints.data(), {8, 3}); });

  nb::class_<CompiledCycle>(m, "Cycle")
      .def("__init__",
           [](CompiledCycle* self, nb::dict spec) { new (self) CompiledCycle(description_of(spec)); },
           "spec"_a, "An arm's step from its description (planner.cycle.compiled_spec).")
      .def("step", &CompiledCycle::step, "inp"_a, nb::rv_policy::take_ownership,
           "One cycle: a planner.cycle.CycleInput in, its CycleOutput out.");
}
