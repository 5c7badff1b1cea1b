// The collision QP (planner/qp.py, ActiveSetQP): min ½‖J q̇ − (v_e, ω)‖²_W + ½ ε‖q̇‖² subject to
// A q̇ ≤ b and the joint box, solved exactly by DAQP (compiled from its C sources), cold-started,
// with the checks every solve gets: finite, optimal, no row or bound violated by more than 1e-6.
#pragma once

#include <string>
#include <vector>

#include "cycle.hpp"
#include "limits.hpp"

namespace armm {

struct QPResult {
  Vec6 qd = Vec6::Zero();  // zero when not ok
  bool ok = false;
  std::string status;
  int iterations = 0;
  double violation = 0;
  int active_rows = 0;
};

// `rows` is m × 6, row-major; `bounds` m.
QPResult solve_qp(const Description& d, const Mat6& J, const Vec6& twist, const std::vector<double>& rows,
                  const std::vector<double>& bounds, const Box& box);

}  // namespace armm
