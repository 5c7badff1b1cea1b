// The joint box of one cycle (planner/limits.py): velocity, acceleration and position limits, a
// command held `hold` before braking, the ramp the controller shed in `slowing`, the room moved
// ahead along the robot's measured velocities; and the step into it along the change of command.
#pragma once

#include "cycle.hpp"

namespace armm {

struct Box {
  Vec6 lower, upper;
};

Box velocity_bounds(const Description& d, const Vec6& q, const Vec6& qd_prev, double dt, double hold, double slowing,
                    const Vec6& qd_robot, bool acceleration_limited);

// The point on the segment qd_prev → wanted farthest along it inside the box.
Vec6 scale_into_box(const Vec6& wanted, const Vec6& qd_prev, const Box& box);

// The velocity limits (the whole vector scaled, so the TCP keeps its direction), then the box.
Vec6 bounded(const Description& d, const Vec6& wanted, const Vec6& qd_prev, const Box& box);

}  // namespace armm
