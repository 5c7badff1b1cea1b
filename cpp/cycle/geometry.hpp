// The arm's parts and the obstacles as coal shapes, and the distances between them
// (planner/distance.py): the broadphase on bounding spheres, then coal's GJK/EPA for the pairs
// that can matter, with nearest points.
#pragma once

#include "cycle.hpp"

namespace armm {

class Kinematics;

struct Pair {
  int part = 0;
  int obstacle = 0;  // row index
  double distance = 0;  // signed: ≤ 0 is a collision
  Vec3 p_r, p_n, normal;  // on the arm, on the obstacle; n̂ from the obstacle towards the arm
};

class Geometry {
 public:
  explicit Geometry(const Description& description);
  ~Geometry();
  Geometry(const Geometry&) = delete;
  Geometry& operator=(const Geometry&) = delete;

  // Every part where the kinematics (already updated) put its link.
  void place(const Kinematics& kin);
  // This call's obstacles, as shapes placed in {G}.
  void set_obstacles(const Input& in);
  // planner.distance.proximities: every (part, obstacle) nearer than `cutoff`, and for the
  // end-effector parts the nearest pair per obstacle key out to `end_effector_cutoff`.
  void pairs(const Input& in, double cutoff, double end_effector_cutoff, std::vector<Pair>& out);
  // The smallest signed distance from any part to obstacle `row` (every part, no culling).
  double min_distance(int row);
  // A lower bound of the distance from the arm to obstacle `row`'s bounding sphere.
  double lower_bound(const Input& in, int row) const;

  int parts() const;
  int link(int part) const;
  const Mat3& rotation(int part) const;
  const Vec3& center(int part) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace armm
