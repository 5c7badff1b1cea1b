// One control cycle of one arm, compiled: the same step as planner/cycle.py's PythonCycle (the
// reference), operation for operation where the order of floating-point operations decides the
// last bits (sums are written in the reference's order; the build forbids contracting them into
// fused multiply-adds), so that the two agree to rounding: tests/unit/test_cycle_backends.py holds
// them to 1e-9 rad/s on random inputs of every kind.
//
// The step is a function of its input and the arm's description: no clock, no I/O, nothing kept
// from one call to the next but scratch (pinocchio's Data, the obstacles' shapes).
#pragma once

#include <Eigen/Core>

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

namespace armm {

using Vec3 = Eigen::Vector3d;
using Mat3 = Eigen::Matrix3d;
using Mat4 = Eigen::Matrix4d;
using Vec6 = Eigen::Matrix<double, 6, 1>;
using Mat6 = Eigen::Matrix<double, 6, 6>;

// Phases (planner/cycle.py)
enum Phase { PLACE = 0, HOLD = 1, TRACK = 2, RETREAT = 3 };

// The obstacle row (planner/cycle.py): ROW doubles, these offsets.
namespace row {
constexpr int KIND = 0, HAND = 1, LOST = 2, ROTATION = 3, CENTER = 12, SIZE = 15, Z_MAX = 18, VELOCITY = 19,
              BOUND = 22, RECIPROCAL = 23, KEY = 24, WIDTH = 25;
constexpr int BOX = 0, SPHERE = 1, CAPSULE = 2, CYLINDER = 3;
}  // namespace row

// A convex part of the arm, fixed to a joint's frame: a capsule (radius, half length), a
// cylinder (radius, half length) or a box (half sides), as planner/distance.py builds them.
struct PartSpec {
  std::string name;
  int link = 0;           // the pinocchio joint (1..6) whose frame carries it
  Mat4 local = Mat4::Identity();  // its placement in that frame
  int kind = row::CAPSULE;
  Vec3 size = Vec3::Zero();
  double radius = 0.0;       // > 0 for capsules
  double half_length = 0.0;  // of a capsule's axis
  double bound_radius = 0.0; // a sphere about its centre that holds it
  bool end_effector = false; // repelled out to r_c (the potential field acts on the end effector)
};

struct Description {
  std::array<double, 6> d{}, a{}, alpha{};  // standard DH
  Mat4 base = Mat4::Identity();
  Mat4 tool = Mat4::Identity();
  Vec6 q_lower = Vec6::Zero(), q_upper = Vec6::Zero();  // the robot's (the model's)
  std::vector<PartSpec> parts;
  // the planner's joint limits
  Vec6 velocity = Vec6::Zero(), acceleration = Vec6::Zero(), lower = Vec6::Zero(), upper = Vec6::Zero();
  // free-space gains
  double K_a = 0, r_g = 0, K_omega = 0, omega_max = 0, v_tcp_max = 0, sigma_0 = 0, lambda_max = 0,
         reached_position = 0, reached_angle = 0;
  // avoidance gains
  double r_c = 0, K_n = 0, K_t = 0, r1 = 0, r2 = 0, rows_within = 0, v_approach_max = 0, v_recover = 0;
  int max_rows = 16;
  double orientation_weight = 0.1;
  double epsilon = 1e-4;  // the QP's regularisation
};

struct Input {
  int phase = PLACE;
  Vec6 q = Vec6::Zero(), qd = Vec6::Zero(), qd_prev = Vec6::Zero();
  double dt = 0, hold = 0, slowing = 0, latency_s = 0;
  Vec3 p_g = Vec3::Zero();
  Mat3 R_g = Mat3::Identity();
  double max_speed = 0;  // NaN: none
  const double* obstacles = nullptr;  // n_obstacles rows, then n_others rows
  int n_obstacles = 0;
  const double* others = nullptr;
  int n_others = 0;
  const int8_t* turns = nullptr;
  int n_turns = 0;
  // the parts where the last step placed them (parts × 12, or none), and the robot states' stamps:
  // the parts' velocities are their finite differences
  const double* parts_before = nullptr;
  int64_t stamp_ns = 0, parts_before_ns = 0;

  const double* row(int i) const {
    return i < n_obstacles ? obstacles + row::WIDTH * i : others + row::WIDTH * (i - n_obstacles);
  }
  int rows() const { return n_obstacles + n_others; }
};

struct Output {
  int phase = PLACE;
  Vec6 qd = Vec6::Zero();
  Vec3 v_a = Vec3::Zero(), v_r = Vec3::Zero(), v_e = Vec3::Zero(), omega = Vec3::Zero();
  double position_error = 0, angle_error = 0;
  bool reached = false;
  double min_distance = 0;
  int closest = -1;
  std::vector<int64_t> pair_part, pair_obstacle;
  std::vector<double> pair_values;  // pairs × 10: distance, p_r, p_n, n̂
  int rows = 0, active_rows = 0;
  bool qp_ok = true;
  std::string qp_status;
  int qp_iterations = 0;
  std::vector<double> A;  // rows × 6
  std::vector<double> b;
  Vec6 lower = Vec6::Zero(), upper = Vec6::Zero();
  double hand_distance = 0;
  int lost_obstacle = -1;
  double lost_gap = 0;
  std::vector<int8_t> turns;
  std::vector<double> parts;  // parts × 12: rotation row-major, centre
  std::vector<double> part_velocities;  // parts × 3: of their centres, m/s (zero without a placement before)
  Mat4 tcp = Mat4::Identity();
  Eigen::Matrix<double, 8, 3, Eigen::RowMajor> joints;
};

class Cycle {
 public:
  explicit Cycle(const Description& description);
  ~Cycle();
  Cycle(const Cycle&) = delete;
  Cycle& operator=(const Cycle&) = delete;

  void step(const Input& in, Output& out);
  const Description& description() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace armm
