#include "geometry.hpp"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <stdexcept>
#include <unordered_map>

#include <coal/distance.h>
#include <coal/shape/geometric_shapes.h>

#include "kinematics.hpp"

namespace armm {

namespace {

std::unique_ptr<coal::ShapeBase> make_shape(int kind, const Vec3& size) {
  switch (kind) {
    case row::BOX:
      return std::make_unique<coal::Box>(2.0 * size[0], 2.0 * size[1], 2.0 * size[2]);
    case row::SPHERE:
      return std::make_unique<coal::Sphere>(size[0]);
    case row::CAPSULE:
      return std::make_unique<coal::Capsule>(size[0], 2.0 * size[1]);
    case row::CYLINDER:
      return std::make_unique<coal::Cylinder>(size[0], 2.0 * size[1]);
    default:
      throw std::invalid_argument("unknown obstacle kind " + std::to_string(kind));
  }
}

struct Placed {
  std::unique_ptr<coal::ShapeBase> shape;
  int kind = -1;
  Vec3 size = Vec3::Constant(std::numeric_limits<double>::quiet_NaN());
  coal::Transform3s pose;
  unsigned generation = 0;  // counts the shapes this row has had (the solvers below are per shape)
};

// coal's solver of one (part, obstacle shape) pair, kept while the obstacle's shape is: building
// one (its GJK and EPA scratch) costs as much as a query. It keeps nothing from one query to the
// next that changes an answer (the initial guess is the default one; the support hint only
// matters for meshes), as the reference's cache of the same solvers.
struct Solver {
  std::unique_ptr<coal::ComputeDistance> functor;
  unsigned generation = 0;
};

}  // namespace

struct Geometry::Impl {
  std::vector<PartSpec> specs;
  std::vector<Placed> parts;
  std::vector<Placed> obstacles;  // by row: a shape kept while its kind and size stay
  std::vector<Solver> solvers;    // by (row, part)
  std::vector<Mat3> R;
  std::vector<Vec3> c;
  coal::DistanceRequest request;
  coal::DistanceResult result;
  // scratch of pairs()
  std::vector<double> gaps, bounds;
  std::vector<int> candidates;
  std::unordered_map<int, double> best;

  explicit Impl(const Description& d) : specs(d.parts), parts(d.parts.size()), R(d.parts.size()), c(d.parts.size()) {
    for (size_t i = 0; i < specs.size(); ++i) {
      parts[i].kind = specs[i].kind;
      parts[i].size = specs[i].size;
      parts[i].shape = make_shape(specs[i].kind, specs[i].size);
    }
  }

  // planner.distance.ArmCollisionModel.lower_bounds for one pair: the part's axis segment (a
  // capsule's) or centre (a tool's) to the obstacle's bounding sphere, less the radii.
  double lower_bound(int i, const double* r) const {
    const PartSpec& s = specs[i];
    const Vec3 axis = R[i].col(2) * s.half_length;
    const Vec3 a = c[i] - axis;
    const Vec3 ab = (c[i] + axis) - a;
    const double reach = s.radius > 0.0 ? s.radius : s.bound_radius;
    const double length2 = std::max(ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2], 1e-18);
    const Vec3 centre(r[row::CENTER], r[row::CENTER + 1], r[row::CENTER + 2]);
    const Vec3 ac = centre - a;
    const double t = std::min(std::max((ac[0] * ab[0] + ac[1] * ab[1] + ac[2] * ab[2]) / length2, 0.0), 1.0);
    const Vec3 e = centre - (a + t * ab);
    return std::sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) - reach - r[row::BOUND];
  }

  // The signed distance of (part i, obstacle row j); `result` keeps its points until the next query.
  double distance(int i, int j) {
    const Placed& a = parts[i];
    const Placed& b = obstacles[j];
    Solver& solver = solvers[static_cast<size_t>(j) * parts.size() + i];
    if (solver.functor == nullptr || solver.generation != b.generation) {
      solver.functor = std::make_unique<coal::ComputeDistance>(a.shape.get(), b.shape.get());
      solver.generation = b.generation;
    }
    result.clear();  // a DistanceResult keeps the minimum over the calls it has seen
    const double d = (*solver.functor)(a.pose, b.pose, request, result);
    if (!std::isfinite(d)) throw std::runtime_error("non-finite distance between arm part and obstacle");
    return d;
  }
};

Geometry::Geometry(const Description& description) : impl_(std::make_unique<Impl>(description)) {}
Geometry::~Geometry() = default;

int Geometry::parts() const { return static_cast<int>(impl_->specs.size()); }
int Geometry::link(int part) const { return impl_->specs[part].link; }
const Mat3& Geometry::rotation(int part) const { return impl_->R[part]; }
const Vec3& Geometry::center(int part) const { return impl_->c[part]; }

void Geometry::place(const Kinematics& kin) {
  Impl& g = *impl_;
  for (size_t i = 0; i < g.specs.size(); ++i) {
    kin.place(g.specs[i].link, g.specs[i].local, g.R[i], g.c[i]);
    g.parts[i].pose = coal::Transform3s(g.R[i], g.c[i]);
  }
}

void Geometry::set_obstacles(const Input& in) {
  Impl& g = *impl_;
  const int n = in.rows();
  if (static_cast<int>(g.obstacles.size()) < n) {
    g.obstacles.resize(n);
    g.solvers.resize(static_cast<size_t>(n) * g.parts.size());
  }
  for (int i = 0; i < n; ++i) {
    const double* r = in.row(i);
    Placed& o = g.obstacles[i];
    const int kind = static_cast<int>(r[row::KIND]);
    const Vec3 size(r[row::SIZE], r[row::SIZE + 1], r[row::SIZE + 2]);
    if (o.shape == nullptr || o.kind != kind || o.size != size) {
      o.shape = make_shape(kind, size);
      o.kind = kind;
      o.size = size;
      ++o.generation;
    }
    Mat3 R;
    R << r[row::ROTATION], r[row::ROTATION + 1], r[row::ROTATION + 2], r[row::ROTATION + 3], r[row::ROTATION + 4],
        r[row::ROTATION + 5], r[row::ROTATION + 6], r[row::ROTATION + 7], r[row::ROTATION + 8];
    o.pose = coal::Transform3s(R, Vec3(r[row::CENTER], r[row::CENTER + 1], r[row::CENTER + 2]));
  }
}

void Geometry::pairs(const Input& in, double cutoff, double end_effector_cutoff, std::vector<Pair>& out) {
  Impl& g = *impl_;
  out.clear();
  const int n = in.rows();
  const int parts = static_cast<int>(g.specs.size());
  if (n == 0) return;
  const double far = std::max(cutoff, end_effector_cutoff);
  // the broadphase: two lower bounds of each pair's distance, the gap between bounding spheres
  // (which orders the pairs) and the tighter one of lower_bound (which skips them): the reference's
  g.gaps.resize(static_cast<size_t>(parts) * n);
  g.bounds.resize(static_cast<size_t>(parts) * n);
  g.candidates.clear();
  for (int i = 0; i < parts; ++i) {
    const double limit = g.specs[i].end_effector ? far : cutoff;
    for (int j = 0; j < n; ++j) {
      const double* r = in.row(j);
      const double dx = g.c[i][0] - r[row::CENTER], dy = g.c[i][1] - r[row::CENTER + 1],
                   dz = g.c[i][2] - r[row::CENTER + 2];
      const double gap = std::sqrt(dx * dx + dy * dy + dz * dz) - g.specs[i].bound_radius - r[row::BOUND];
      const double bound = g.lower_bound(i, r);
      g.gaps[static_cast<size_t>(i) * n + j] = gap;
      g.bounds[static_cast<size_t>(i) * n + j] = bound;
      if (bound < limit) g.candidates.push_back(i * n + j);
    }
  }
  // visited by increasing gap (a stable sort, as the reference's)
  std::stable_sort(g.candidates.begin(), g.candidates.end(),
                   [&](int a, int b) { return g.gaps[a] < g.gaps[b]; });
  g.best.clear();
  for (const int flat : g.candidates) {
    const int i = flat / n, j = flat % n;
    const double bound = g.bounds[flat];
    const int key = static_cast<int>(in.row(j)[row::KEY]);
    auto found = g.best.find(key);
    double nearest = found == g.best.end() ? std::numeric_limits<double>::infinity() : found->second;
    if (bound >= cutoff && bound >= nearest) continue;  // an end-effector pair that cannot be this key's nearest
    const double d = g.distance(i, j);
    if (d >= (g.specs[i].end_effector ? far : cutoff)) continue;
    if (d < nearest) g.best[key] = nearest = d;
    if (d < cutoff || d <= nearest) {
      Pair p;
      p.part = i;
      p.obstacle = j;
      p.distance = g.result.min_distance;
      p.p_r = g.result.nearest_points[0];
      p.p_n = g.result.nearest_points[1];
      p.normal = -g.result.normal;
      out.push_back(p);
    }
  }
}

double Geometry::min_distance(int row) {
  Impl& g = *impl_;
  double out = std::numeric_limits<double>::infinity();
  for (int i = 0; i < static_cast<int>(g.parts.size()); ++i) out = std::min(out, g.distance(i, row));
  return out;
}

double Geometry::lower_bound(const Input& in, int j) const {
  const Impl& g = *impl_;
  const double* r = in.row(j);
  double out = std::numeric_limits<double>::infinity();
  for (size_t i = 0; i < g.specs.size(); ++i) out = std::min(out, g.lower_bound(static_cast<int>(i), r));
  return out;
}

}  // namespace armm
