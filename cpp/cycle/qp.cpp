#include "qp.hpp"

#include <cmath>

extern "C" {
#include "api.h"
}

namespace armm {

namespace {

constexpr double VIOLATION_TOLERANCE = 1e-6;
constexpr double ACTIVE_TOLERANCE = 1e-7;

std::string daqp_status(int flag) {
  switch (flag) {
    case 1: return "solved";
    case 2: return "solved (soft)";
    case -1: return "infeasible";
    case -2: return "cycling";
    case -3: return "unbounded";
    case -4: return "iteration limit";
    case -5: return "non-convex";
    case -6: return "initial point infeasible";
    default: return "daqp exit " + std::to_string(flag);
  }
}

}  // namespace

QPResult solve_qp(const Description& d, const Mat6& J, const Vec6& twist, const std::vector<double>& rows,
                  const std::vector<double>& bounds, const Box& box) {
  const int m = static_cast<int>(bounds.size());
  Vec6 W;
  W << 1.0, 1.0, 1.0, d.orientation_weight, d.orientation_weight, d.orientation_weight;
  // (H, g) of ½ q̇ᵀHq̇ + gᵀq̇ = ½‖J q̇ − twist‖²_W + ½ ε‖q̇‖² + const
  const Mat6 JW = J.transpose() * W.asDiagonal();
  Eigen::Matrix<double, 6, 6, Eigen::RowMajor> H = JW * J;
  for (int i = 0; i < 6; ++i) H(i, i) += d.epsilon;
  Vec6 g = -(JW * twist);
  // the first 6 bounds are DAQP's simple bounds on q̇, the rest those of A's rows
  std::vector<double> upper(6 + m), lower(6 + m);
  std::vector<int> sense(6 + m, 0);
  for (int i = 0; i < 6; ++i) {
    upper[i] = box.upper[i];
    lower[i] = box.lower[i];
  }
  for (int k = 0; k < m; ++k) {
    upper[6 + k] = bounds[k];
    lower[6 + k] = -1e30;  // DAQP's "no lower bound"
  }
  std::vector<double> A(rows);  // DAQP takes non-const pointers
  Vec6 x = Vec6::Zero();
  std::vector<double> lam(6 + m);
  DAQPProblem problem{6, 6 + m, 6, H.data(), g.data(), m ? A.data() : nullptr, upper.data(), lower.data(),
                      sense.data(), nullptr, 0, 0};
  DAQPSettings settings;
  daqp_default_settings(&settings);
  DAQPResult result{x.data(), lam.data(), 0, 0, 0, 0, 0, 0, 0};
  daqp_quadprog(&result, &problem, &settings);
  const int flag = result.exitflag;
  QPResult out;
  out.status = daqp_status(flag);
  out.iterations = result.iter;
  for (int i = 0; i < 6; ++i) {
    if (!std::isfinite(x[i])) {
      out.status += " (non-finite)";
      out.violation = INFINITY;
      return out;
    }
  }
  double violation = 0.0;
  int active = 0;
  for (int k = 0; k < m; ++k) {
    double ax = 0.0;
    for (int i = 0; i < 6; ++i) ax += rows[6 * k + i] * x[i];
    const double slack = ax - bounds[k];
    if (slack > violation) violation = slack;
    if (slack > -ACTIVE_TOLERANCE) ++active;
  }
  for (int i = 0; i < 6; ++i) {
    if (x[i] - box.upper[i] > violation) violation = x[i] - box.upper[i];
    if (box.lower[i] - x[i] > violation) violation = box.lower[i] - x[i];
  }
  out.violation = violation;
  out.ok = (flag == 1 || flag == 2) && violation <= VIOLATION_TOLERANCE;
  if (out.ok) {  // (a failed solve has no active set: its iterate is whatever DAQP stopped at)
    out.qd = x;
    out.active_rows = active;
  }
  return out;
}

}  // namespace armm
