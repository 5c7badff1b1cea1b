// The step (planner/cycle.py, planner/avoidance.py, planner/step.py, planner/potential.py): the
// TCP twist from the potential field (eq. 5), its repulsion with the tangent of Algorithm 2b and
// the detour weights, then the joint velocities — damped least squares in free space, the
// collision QP with one damper row per close pair otherwise (eqs. 6–10, with the moving-obstacle
// feed-forward) — and the retreat from the hand. The reference's comments say why each term is
// what it is; this file follows its order of operations.
#include <Eigen/Cholesky>
#include <Eigen/LU>
#include <Eigen/SVD>

#include <algorithm>
#include <cmath>
#include <limits>

#include "cycle.hpp"
#include "geometry.hpp"
#include "kinematics.hpp"
#include "limits.hpp"
#include "qp.hpp"

namespace armm {

namespace {

constexpr double INF = std::numeric_limits<double>::infinity();
enum Turn : int8_t { NONE = 0, LEFT = 1, RIGHT = -1 };

double smoothing(double d, double r1, double r2) {
  if (d <= r1) return 0.0;
  if (d >= r2) return 1.0;
  const double s = std::sin(0.5 * M_PI * (d - r1) / (r2 - r1));
  return s * s;
}

double damper_bound(double d, double closing, double s_d, double v_approach_max, double v_recover, double r1) {
  const double limit = d <= r1 ? -v_recover : s_d * v_approach_max;
  return limit - closing;
}

int8_t turn_side(const Vec3& p_e, const Vec3& p_g, const Vec3& c) {
  const double a0 = c[0] - p_e[0], a1 = c[1] - p_e[1];
  const double g0 = p_g[0] - p_e[0], g1 = p_g[1] - p_e[1];
  const double cross_z = a0 * g1 - a1 * g0;
  return cross_z > 0.0 ? LEFT : RIGHT;
}

Vec3 tangent(const Vec3& n, int8_t turn, bool above_top) {
  double x = n[1], y = -n[0];
  if (turn != LEFT) {
    x = -x;
    y = -y;
  }
  const double z = above_top ? 0.0 : 1.0;
  const double norm = std::sqrt(x * x + y * y + z * z);
  if (norm > 1e-12) return Vec3(x / norm, y / norm, z / norm);
  return Vec3::Zero();
}

Vec6 lu_solve(const Mat6& J, const Vec6& x) { return J.partialPivLu().solve(x); }

// (x, y, z) scaled down to `limit` where its norm exceeds it (no limit where limit <= 0); the
// reference's operations in its order, so the two agree to the last bit.
void clip_norm(double& x, double& y, double& z, double limit) {
  const double norm = std::sqrt(x * x + y * y + z * z);
  if (norm > limit && limit > 0.0) {
    const double clip = limit / norm;
    x *= clip;
    y *= clip;
    z *= clip;
  }
}

struct Dls {
  Vec6 qd;
  bool undamped;
};

// planner.step.undamped_solution, else planner.step.damped_least_squares
Dls joint_task(const Description& d, const Mat6& J, const Vec6& twist) {
  Mat6 shifted = J.transpose() * J;
  for (int i = 0; i < 6; ++i) shifted(i, i) -= d.sigma_0 * d.sigma_0;
  Eigen::LLT<Mat6> llt(shifted);
  if (llt.info() == Eigen::Success) return {lu_solve(J, twist), true};
  Eigen::JacobiSVD<Mat6> svd(J, Eigen::ComputeFullU | Eigen::ComputeFullV);
  const Vec6 S = svd.singularValues();
  const double sigma_min = S[5];
  if (sigma_min >= d.sigma_0) return {lu_solve(J, twist), false};
  const double ratio = sigma_min / d.sigma_0;
  const double lam2 = d.lambda_max * d.lambda_max * (1.0 - ratio * ratio);
  const Vec6 projected = svd.matrixU().transpose() * twist;
  Vec6 scaled;
  for (int i = 0; i < 6; ++i) scaled[i] = S[i] / (S[i] * S[i] + lam2) * projected[i];
  return {svd.matrixV() * scaled, false};
}

}  // namespace

struct Cycle::Impl {
  Description d;
  Kinematics kin;
  Geometry geometry;
  std::vector<Pair> pairs;

  explicit Impl(const Description& description) : d(description), kin(description), geometry(description) {}

  // planner.step.tcp_twist: (v_a, ω, position error, angle error) at the kinematics' state.
  void twist(const Input& in, Output& out) const {
    const Vec3& p_e = kin.tcp_translation();
    const double v_max = max_speed(in);
    const double ex = p_e[0] - in.p_g[0], ey = p_e[1] - in.p_g[1], ez = p_e[2] - in.p_g[2];
    const double position_error = std::sqrt(ex * ex + ey * ey + ez * ez);
    double vx = 0.0, vy = 0.0, vz = 0.0;
    if (!(position_error < 1e-12)) {  // the attraction of eq. 5b, clipped to v_max
      const double scale = -d.K_a * (1.0 - std::exp(-position_error / d.r_g)) / position_error;
      vx = ex * scale;
      vy = ey * scale;
      vz = ez * scale;
      clip_norm(vx, vy, vz, v_max);
    }
    const Mat3 error = in.R_g * kin.tcp_rotation().transpose();
    const Vec3 w = log3(error);
    double wx = w[0], wy = w[1], wz = w[2];
    const double angle_error = std::sqrt(wx * wx + wy * wy + wz * wz);
    wx *= d.K_omega;
    wy *= d.K_omega;
    wz *= d.K_omega;
    clip_norm(wx, wy, wz, d.omega_max);
    out.v_a = Vec3(vx, vy, vz);
    out.omega = Vec3(wx, wy, wz);
    out.position_error = position_error;
    out.angle_error = angle_error;
  }

  double max_speed(const Input& in) const {
    return std::isnan(in.max_speed) ? d.v_tcp_max : std::min(d.v_tcp_max, in.max_speed);
  }

  // planner.avoidance.closest_by_obstacle with the inputs: the nearest pair per key, keys in the
  // order they first appear among the pairs.
  static void closest_by_key(const Input& in, const std::vector<int>& which, const std::vector<Pair>& pairs,
                             std::vector<std::pair<int, int>>& out) {
    out.clear();
    for (const int k : which) {
      const int key = static_cast<int>(in.row(pairs[k].obstacle)[row::KEY]);
      auto found = std::find_if(out.begin(), out.end(), [&](const auto& e) { return e.first == key; });
      if (found == out.end()) {
        out.emplace_back(key, k);
      } else if (pairs[k].distance < pairs[found->second].distance) {
        found->second = k;
      }
    }
  }

  // The tracking step (planner.avoidance.AvoidancePlanner.step).
  void track(const Input& in, Output& out) {
    twist(in, out);
    const Vec3& p_e = kin.tcp_translation();
    const double v_max = max_speed(in);
    const double r_c = d.r_c;
    std::vector<int> near;
    for (int k = 0; k < static_cast<int>(pairs.size()); ++k) {
      if (pairs[k].distance <= r_c) near.push_back(k);
    }
    // the detour weight per key, at its most cautious pair
    const Vec3 to_goal = in.p_g - p_e;
    std::vector<std::pair<int, double>> weights;
    if (!near.empty()) {
      const double tx = to_goal[0], ty = to_goal[1], tz = to_goal[2];
      const double horizon = v_max > 0 ? std::sqrt(tx * tx + ty * ty + tz * tz) / v_max : 0.0;
      for (const int k : near) {
        const Pair& p = pairs[k];
        const double* o = in.row(p.obstacle);
        const double n0 = p.normal[0], n1 = p.normal[1], n2 = p.normal[2];
        const double u0 = o[row::VELOCITY], u1 = o[row::VELOCITY + 1], u2 = o[row::VELOCITY + 2];
        const int key = static_cast<int>(o[row::KEY]);
        const double closing = std::max(0.0, n0 * u0 + n1 * u1 + n2 * u2) * horizon;
        const double approach = closing - (n0 * tx + n1 * ty + n2 * tz);
        if (approach <= 0.0) continue;
        const double w = (1.0 - smoothing(p.distance - approach, d.r1, d.r2)) * std::min(1.0, approach / d.r1);
        auto found = std::find_if(weights.begin(), weights.end(), [&](const auto& e) { return e.first == key; });
        if (found == weights.end()) {
          if (w > 0.0) weights.emplace_back(key, w);
        } else if (w > found->second) {
          found->second = w;
        }
      }
    }
    std::vector<int8_t>& turns = out.turns;
    std::vector<bool> repelling(turns.size(), false);
    std::vector<std::pair<int, int>> closest;
    closest_by_key(in, near, pairs, closest);
    double rx = 0.0, ry = 0.0, rz = 0.0;
    for (const auto& [key, k] : closest) {
      if (key >= 0 && key < static_cast<int>(turns.size())) repelling[key] = true;
      const Pair& p = pairs[k];
      const double* o = in.row(p.obstacle);
      int8_t turn = key >= 0 && key < static_cast<int>(turns.size()) ? turns[key] : NONE;
      if (turn == NONE) {
        turn = turn_side(p_e, in.p_g, Vec3(o[row::CENTER], o[row::CENTER + 1], o[row::CENTER + 2]));
        if (key >= 0 && key < static_cast<int>(turns.size())) turns[key] = turn;
      }
      auto found = std::find_if(weights.begin(), weights.end(), [&](const auto& e) { return e.first == key; });
      const double weight = found == weights.end() ? 0.0 : found->second;
      if (weight == 0.0) continue;  // the straight way to the goal stays clear of it
      const Vec3 t = tangent(p.normal, turn, p_e[2] >= o[row::Z_MAX]);
      const double fade = std::exp(-std::max(p.distance, 0.0) / r_c);
      const double n0 = p.normal[0], n1 = p.normal[1], n2 = p.normal[2];
      rx += weight * ((d.K_n * n0 + d.K_t * t[0]) * fade);
      ry += weight * ((d.K_n * n1 + d.K_t * t[1]) * fade);
      rz += weight * ((d.K_n * n2 + d.K_t * t[2]) * fade);
    }
    for (size_t key = 0; key < turns.size(); ++key) {
      if (!repelling[key]) turns[key] = NONE;
    }
    out.v_r = Vec3(rx, ry, rz);
    double ex = out.v_a[0] + rx, ey = out.v_a[1] + ry, ez = out.v_a[2] + rz;
    clip_norm(ex, ey, ez, v_max);
    out.v_e = Vec3(ex, ey, ez);
    std::vector<int> all(pairs.size());
    for (size_t k = 0; k < pairs.size(); ++k) all[k] = static_cast<int>(k);
    joint_velocities(in, out.v_e, out.omega, all, out);
    out.reached = out.position_error <= d.reached_position && out.angle_error <= d.reached_angle;
  }

  // Emergency standby (planner.avoidance.AvoidancePlanner.retreat): only the normal repulsion
  // from the hands, every other damper row kept.
  void retreat(const Input& in, Output& out) {
    // the nearest pair per obstacle row (not per key), rows in the order they first appear
    std::vector<std::pair<int, int>> closest;
    for (int k = 0; k < static_cast<int>(pairs.size()); ++k) {
      const int o = pairs[k].obstacle;
      auto found = std::find_if(closest.begin(), closest.end(), [&](const auto& e) { return e.first == o; });
      if (found == closest.end()) {
        closest.emplace_back(o, k);
      } else if (pairs[k].distance < pairs[found->second].distance) {
        found->second = k;
      }
    }
    Vec3 v_r = Vec3::Zero();
    for (const auto& [o, k] : closest) {
      if (in.row(o)[row::HAND] == 0.0) continue;
      const Pair& p = pairs[k];
      const double fade = std::exp(-std::max(p.distance, 0.0) / d.r_c);
      for (int i = 0; i < 3; ++i) v_r[i] = v_r[i] + d.K_n * p.normal[i] * fade;
    }
    Vec3 v_e = v_r;
    const double norm = std::sqrt(v_r[0] * v_r[0] + v_r[1] * v_r[1] + v_r[2] * v_r[2]);
    if (norm > d.v_tcp_max && d.v_tcp_max > 0.0) v_e = v_r * (d.v_tcp_max / norm);
    std::vector<int> others;  // no damper rows for the hand itself
    for (int k = 0; k < static_cast<int>(pairs.size()); ++k) {
      if (in.row(pairs[k].obstacle)[row::HAND] == 0.0) others.push_back(k);
    }
    out.v_a = Vec3::Zero();
    out.omega = Vec3::Zero();
    out.v_r = v_r;
    out.v_e = v_e;
    out.position_error = 0.0;
    out.angle_error = 0.0;
    out.reached = false;
    joint_velocities(in, v_e, Vec3::Zero(), others, out);
  }

  // planner.avoidance.AvoidancePlanner._joint_velocities: DLS in free space, the collision QP
  // when any of the pairs `which` is within rows_within.
  void joint_velocities(const Input& in, const Vec3& v_e, const Vec3& omega, const std::vector<int>& which,
                        Output& out) {
    Vec6 twist;
    twist << v_e, omega;
    const Box box = velocity_bounds(d, in.q, in.qd_prev, in.dt, in.hold, in.slowing, in.qd, true);
    const Mat6 J = kin.tcp_jacobian();
    const Dls task = joint_task(d, J, twist);
    std::vector<int> close;
    for (const int k : which) {
      if (pairs[k].distance < d.rows_within) close.push_back(k);
    }
    out.lower = box.lower;
    out.upper = box.upper;
    out.qp_iterations = 0;
    out.A.clear();
    out.b.clear();
    if (close.empty()) {
      out.qd = bounded(d, task.qd, in.qd_prev, box);
      out.rows = 0;
      out.active_rows = 0;
      out.qp_ok = true;
      out.qp_status = "free space";
      return;
    }
    if (static_cast<int>(close.size()) > d.max_rows) {
      std::stable_sort(close.begin(), close.end(),
                       [&](int a, int b) { return pairs[a].distance < pairs[b].distance; });
      close.resize(d.max_rows);
    }
    damper_rows(in, close, out.A, out.b);
    const int m = static_cast<int>(close.size());
    out.rows = m;
    if (task.undamped) {  // the exact task solution inside every row and the box is the QP's optimum
      bool inside = true;
      for (int i = 0; i < 6 && inside; ++i) inside = task.qd[i] >= box.lower[i] && task.qd[i] <= box.upper[i];
      for (int k = 0; k < m && inside; ++k) {
        double ax = 0.0;
        for (int i = 0; i < 6; ++i) ax += out.A[6 * k + i] * task.qd[i];
        inside = ax <= out.b[k];
      }
      if (inside) {
        out.qd = task.qd;
        out.active_rows = 0;
        out.qp_ok = true;
        out.qp_status = "rows inactive";
        return;
      }
    }
    QPResult result = solve_qp(d, J, twist, out.A, out.b, box);
    Box used = box;
    if (!result.ok) {
      // clearance before smoothness: the velocity and position limits only
      const Box relaxed = velocity_bounds(d, in.q, in.qd_prev, in.dt, in.hold, in.slowing, in.qd, false);
      QPResult retry = solve_qp(d, J, twist, out.A, out.b, relaxed);
      if (retry.ok) {
        retry.status = "solved, acceleration limit relaxed";
        retry.iterations += result.iterations;
        result = retry;
        used = relaxed;
        out.lower = relaxed.lower;
        out.upper = relaxed.upper;
      }
    }
    out.qp_iterations = result.iterations;
    out.qp_ok = result.ok;
    out.qp_status = result.status;
    out.active_rows = result.active_rows;
    if (result.ok) {  // the box is the robot's own limits: enforced exactly
      for (int i = 0; i < 6; ++i) out.qd[i] = std::min(std::max(result.qd[i], used.lower[i]), used.upper[i]);
    } else {
      out.qd = result.qd;
    }
  }

  // One row of A q̇ ≤ b per close pair, with the moving-obstacle feed-forward
  // (planner.avoidance.AvoidancePlanner._damper_rows, planner.kinematics.ArmKinematics.normal_rows).
  void damper_rows(const Input& in, const std::vector<int>& close, std::vector<double>& A, std::vector<double>& b) {
    const Mat6& Jw = kin.world_jacobian();
    A.assign(6 * close.size(), 0.0);
    b.resize(close.size());
    for (size_t r = 0; r < close.size(); ++r) {
      const Pair& p = pairs[close[r]];
      const double n0 = -p.normal[0], n1 = -p.normal[1], n2 = -p.normal[2];  // the row is −n̂ᵀ J_c,v
      const double p0 = p.p_r[0], p1 = p.p_r[1], p2 = p.p_r[2];
      const double w[6] = {n0, n1, n2, p1 * n2 - p2 * n1, p2 * n0 - p0 * n2, p0 * n1 - p1 * n0};
      const int link = geometry.link(p.part);
      for (int i = 0; i < link && i < 6; ++i) {
        double s = 0.0;
        for (int k = 0; k < 6; ++k) s += w[k] * Jw(k, i);
        A[6 * r + i] = s;
      }
      const double* o = in.row(p.obstacle);
      double dist = p.distance;
      if (o[row::RECIPROCAL] != 0.0) {
        b[r] = 0.5 * damper_bound(dist, 0.0, smoothing(dist, d.r1, d.r2), d.v_approach_max, d.v_recover, d.r1);
        continue;
      }
      const double closing = -n0 * o[row::VELOCITY] + -n1 * o[row::VELOCITY + 1] + -n2 * o[row::VELOCITY + 2];
      if (closing > 0.0) dist -= closing * in.latency_s;  // nearer by now than when it was seen
      b[r] = damper_bound(dist, closing, smoothing(dist, d.r1, d.r2), d.v_approach_max, d.v_recover, d.r1);
    }
  }

  void step(const Input& in, Output& out) {
    out.phase = in.phase;
    out.turns.assign(in.turns, in.turns + in.n_turns);
    kin.update(in.q);
    geometry.place(kin);
    pairs.clear();
    geometry.set_obstacles(in);
    if (in.phase != PLACE) geometry.pairs(in, d.rows_within, std::max(d.r_c, d.rows_within), pairs);
    out.qd.setZero();
    out.v_a.setZero();
    out.v_r.setZero();
    out.v_e.setZero();
    out.omega.setZero();
    out.position_error = out.angle_error = 0.0;
    out.reached = false;
    out.rows = out.active_rows = out.qp_iterations = 0;
    out.qp_ok = true;
    out.qp_status.clear();
    out.A.clear();
    out.b.clear();
    out.lower.setZero();
    out.upper.setZero();
    if (in.phase == TRACK) {
      track(in, out);
    } else if (in.phase == RETREAT) {
      retreat(in, out);
    }
    // the pairs, the hand, a lost obstacle near the arm
    const size_t n = pairs.size();
    out.pair_part.resize(n);
    out.pair_obstacle.resize(n);
    out.pair_values.resize(10 * n);
    out.closest = -1;
    out.min_distance = INF;
    for (size_t k = 0; k < n; ++k) {
      const Pair& p = pairs[k];
      out.pair_part[k] = p.part;
      out.pair_obstacle[k] = p.obstacle;
      double* v = &out.pair_values[10 * k];
      v[0] = p.distance;
      for (int i = 0; i < 3; ++i) {
        v[1 + i] = p.p_r[i];
        v[4 + i] = p.p_n[i];
        v[7 + i] = p.normal[i];
      }
      if (p.distance < out.min_distance) {
        out.min_distance = p.distance;
        out.closest = static_cast<int>(k);
      }
    }
    out.hand_distance = INF;
    out.lost_obstacle = -1;
    out.lost_gap = INF;
    if (in.phase != PLACE) {
      for (int j = 0; j < in.rows(); ++j) {
        if (in.row(j)[row::HAND] != 0.0) out.hand_distance = std::min(out.hand_distance, geometry.min_distance(j));
      }
      for (int j = 0; j < in.n_obstacles; ++j) {
        if (in.row(j)[row::LOST] == 0.0) continue;
        const double gap = geometry.lower_bound(in, j);
        if (gap <= d.r_c) {
          out.lost_obstacle = j;
          out.lost_gap = gap;
          break;
        }
      }
    }
    const int parts = geometry.parts();
    out.parts.resize(12 * parts);
    out.part_velocities.assign(3 * parts, 0.0);
    const bool moved = in.parts_before != nullptr && in.parts_before_ns > 0 && in.stamp_ns > in.parts_before_ns;
    const double per_s = moved ? 1e9 / static_cast<double>(in.stamp_ns - in.parts_before_ns) : 0.0;
    for (int i = 0; i < parts; ++i) {
      const Mat3& R = geometry.rotation(i);
      const Vec3& c = geometry.center(i);
      double* v = &out.parts[12 * i];
      for (int r = 0; r < 3; ++r) {
        for (int col = 0; col < 3; ++col) v[3 * r + col] = R(r, col);
        v[9 + r] = c[r];
        if (moved) out.part_velocities[3 * i + r] = (c[r] - in.parts_before[12 * i + 9 + r]) * per_s;
      }
    }
    out.tcp.setIdentity();
    out.tcp.topLeftCorner<3, 3>() = kin.tcp_rotation();
    out.tcp.topRightCorner<3, 1>() = kin.tcp_translation();
    kin.chain(out.joints);
  }
};

Cycle::Cycle(const Description& description) : impl_(std::make_unique<Impl>(description)) {}
Cycle::~Cycle() = default;

void Cycle::step(const Input& in, Output& out) { impl_->step(in, out); }
const Description& Cycle::description() const { return impl_->d; }

}  // namespace armm
