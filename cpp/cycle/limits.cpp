#include "limits.hpp"

#include <algorithm>
#include <cmath>

namespace armm {

Box velocity_bounds(const Description& d, const Vec6& q, const Vec6& qd_prev, double dt, double hold_s,
                    double slowing_s, const Vec6& qd_robot, bool acceleration_limited) {
  const double hold = hold_s > dt ? hold_s : dt;
  const double slowing = slowing_s > dt ? slowing_s : dt;
  const double inv_hold = 1.0 / hold;
  Box box;
  for (int i = 0; i < 6; ++i) {
    const double q_i = q[i] + qd_robot[i] * slowing;  // the room where the command will take effect
    const double p_i = qd_prev[i];
    const double v_i = d.velocity[i], a = d.acceleration[i];
    const double two_a = 2.0 * a, a_dt = a * dt, a_slow = a * slowing, half = a * hold, half2 = half * half;
    const double slack = 0.0;
    double room_up = d.upper[i] - q_i;
    if (room_up < 0.0) room_up = 0.0;
    double room_down = q_i - d.lower[i];
    if (room_down < 0.0) room_down = 0.0;
    double excess = room_up - slack;
    const double brake_up = std::sqrt(excess > 0.0 ? half2 + two_a * excess : half2) - half;
    excess = room_down - slack;
    const double brake_down = std::sqrt(excess > 0.0 ? half2 + two_a * excess : half2) - half;
    double u = v_i;
    if (acceleration_limited) {
      double reach = p_i + a_dt;
      if (p_i < 0.0) {  // slowing towards zero: what the controller's ramp shed meanwhile
        double slowed = p_i + a_slow;
        if (slowed > 0.0) slowed = 0.0;
        if (slowed > reach) reach = slowed;
      }
      if (reach < u) u = reach;
    }
    if (brake_up < u) u = brake_up;
    if (room_up * inv_hold < u) u = room_up * inv_hold;
    double lo = -v_i;
    if (acceleration_limited) {
      double reach = p_i - a_dt;
      if (p_i > 0.0) {
        double slowed = p_i - a_slow;
        if (slowed < 0.0) slowed = 0.0;
        if (slowed < reach) reach = slowed;
      }
      if (reach > lo) lo = reach;
    }
    if (-brake_down > lo) lo = -brake_down;
    if (-room_down * inv_hold > lo) lo = -room_down * inv_hold;
    if (lo > u) {  // already too fast towards a limit: brake as hard as allowed, never an empty box
      lo = u = p_i > a_slow ? p_i - a_slow : (p_i < -a_slow ? p_i + a_slow : 0.0);
    }
    box.lower[i] = lo;
    box.upper[i] = u;
  }
  return box;
}

Vec6 scale_into_box(const Vec6& wanted, const Vec6& qd_prev, const Box& box) {
  Vec6 step;
  double alpha = 1.0;
  for (int i = 0; i < 6; ++i) {
    step[i] = wanted[i] - qd_prev[i];
    if (step[i] > 1e-15) {
      alpha = std::min(alpha, (box.upper[i] - qd_prev[i]) / step[i]);
    } else if (step[i] < -1e-15) {
      alpha = std::min(alpha, (box.lower[i] - qd_prev[i]) / step[i]);
    }
  }
  alpha = std::max(alpha, 0.0);
  Vec6 out;
  for (int i = 0; i < 6; ++i) out[i] = std::min(std::max(qd_prev[i] + alpha * step[i], box.lower[i]), box.upper[i]);
  return out;
}

Vec6 bounded(const Description& d, const Vec6& wanted, const Vec6& qd_prev, const Box& box) {
  double ratio = 0.0;
  for (int i = 0; i < 6; ++i) {
    const double r = std::abs(wanted[i]) / d.velocity[i];
    if (i == 0 || r > ratio) ratio = r;
  }
  Vec6 scaled = wanted;
  if (ratio > 1.0) {
    for (int i = 0; i < 6; ++i) scaled[i] = wanted[i] / ratio;
  }
  return scale_into_box(scaled, qd_prev, box);
}

}  // namespace armm
