#include "kinematics.hpp"

#include <cmath>

#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/spatial/explog.hpp>

namespace armm {

namespace {

// The constant part Tz(d)·Tx(a)·Rx(α) of a standard DH link transform (planner/kinematics.py).
Mat4 dh_link_transform(double d, double a, double alpha) {
  const double ca = std::cos(alpha), sa = std::sin(alpha);
  Mat4 T;
  T << 1.0, 0, 0, a, 0, ca, -sa, 0, 0, sa, ca, d, 0, 0, 0, 1.0;
  return T;
}

}  // namespace

struct Kinematics::Impl {
  pinocchio::Model model;
  pinocchio::Data data;
  pinocchio::FrameIndex tcp = 0, flange = 0;
  Mat3 tcp_R;
  Vec3 tcp_p;
  Mat6 J;

  explicit Impl(const Description& d) {
    pinocchio::SE3 placement(d.base);
    pinocchio::JointIndex parent = 0;
    for (int i = 0; i < 6; ++i) {
      Eigen::VectorXd effort = Eigen::VectorXd::Constant(1, 150.0);
      Eigen::VectorXd velocity = Eigen::VectorXd::Constant(1, M_PI);
      Eigen::VectorXd lower = Eigen::VectorXd::Constant(1, d.q_lower[i]);
      Eigen::VectorXd upper = Eigen::VectorXd::Constant(1, d.q_upper[i]);
      const pinocchio::JointIndex joint = model.addJoint(parent, pinocchio::JointModelRZ(), placement,
                                                         "joint" + std::to_string(i + 1), effort, velocity,
                                                         lower, upper);
      model.appendBodyToJoint(joint, pinocchio::Inertia::Zero(), pinocchio::SE3::Identity());
      placement = pinocchio::SE3(dh_link_transform(d.d[i], d.a[i], d.alpha[i]));
      parent = joint;
    }
    flange = model.addFrame(pinocchio::Frame("flange", parent, placement, pinocchio::OP_FRAME));
    const pinocchio::SE3 tool_placement = placement * pinocchio::SE3(d.tool);
    tcp = model.addFrame(pinocchio::Frame("tcp", parent, model.frames[flange].parentFrame, tool_placement,
                                          pinocchio::OP_FRAME));
    data = pinocchio::Data(model);
  }
};

Kinematics::Kinematics(const Description& description) : impl_(std::make_unique<Impl>(description)) {
  update(Vec6::Zero());
}

Kinematics::~Kinematics() = default;

void Kinematics::update(const Vec6& q) {
  Impl& k = *impl_;
  const Eigen::VectorXd qv = q;
  pinocchio::computeJointJacobians(k.model, k.data, qv);
  pinocchio::updateFramePlacement(k.model, k.data, k.tcp);
  k.tcp_R = k.data.oMf[k.tcp].rotation();
  k.tcp_p = k.data.oMf[k.tcp].translation();
  k.J = k.data.J;
}

const Mat3& Kinematics::tcp_rotation() const { return impl_->tcp_R; }
const Vec3& Kinematics::tcp_translation() const { return impl_->tcp_p; }

Mat6 Kinematics::tcp_jacobian() const {
  Impl& k = *impl_;
  pinocchio::Data::Matrix6x J(6, 6);
  J.setZero();
  pinocchio::getFrameJacobian(k.model, k.data, k.tcp, pinocchio::LOCAL_WORLD_ALIGNED, J);
  return J;
}

const Mat6& Kinematics::world_jacobian() const { return impl_->J; }

void Kinematics::place(int link, const Mat4& local, Mat3& R, Vec3& p) const {
  const pinocchio::SE3 placed = impl_->data.oMi[link].act(pinocchio::SE3(local));
  R = placed.rotation();
  p = placed.translation();
}

void Kinematics::chain(Eigen::Matrix<double, 8, 3, Eigen::RowMajor>& out) const {
  const Impl& k = *impl_;
  for (int j = 1; j <= 6; ++j) out.row(j - 1) = k.data.oMi[j].translation().transpose();
  const pinocchio::SE3 flange = k.data.oMi[6] * k.model.frames[k.flange].placement;
  out.row(6) = flange.translation().transpose();
  out.row(7) = k.tcp_p.transpose();
}

Mat4 Kinematics::flange_placement() const { return impl_->model.frames[impl_->flange].placement.toHomogeneousMatrix(); }

Vec3 log3(const Mat3& R) { return pinocchio::log3(R); }

}  // namespace armm
