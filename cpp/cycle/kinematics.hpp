// The arm's kinematics in pinocchio, built as planner/kinematics.py builds it (the same standard
// DH chain, base placement and TCP frame), behind an interface of Eigen types only: pinocchio's
// headers cost a translation unit ≈ 13 s and 1 GB to compile, so only kinematics.cpp includes them.
#pragma once

#include "cycle.hpp"

namespace armm {

class Kinematics {
 public:
  explicit Kinematics(const Description& description);
  ~Kinematics();
  Kinematics(const Kinematics&) = delete;
  Kinematics& operator=(const Kinematics&) = delete;

  // Forward kinematics and every joint Jacobian at q (pinocchio's computeJointJacobians), then
  // the TCP frame's placement.
  void update(const Vec6& q);
  const Mat3& tcp_rotation() const;
  const Vec3& tcp_translation() const;
  // The TCP's 6×6 geometric Jacobian, rows (v, ω) in {G} (LOCAL_WORLD_ALIGNED).
  Mat6 tcp_jacobian() const;
  // The world Jacobian of every joint (pinocchio's data.J): column i the joint's twist in {G}.
  const Mat6& world_jacobian() const;
  // A part fixed to a joint's frame, placed: oMi[link] · local.
  void place(int link, const Mat4& local, Mat3& R, Vec3& p) const;
  // Joints 1..6, the flange and the TCP, in {G}: a polyline of the arm.
  void chain(Eigen::Matrix<double, 8, 3, Eigen::RowMajor>& out) const;
  Mat4 flange_placement() const;  // in the frame of joint 6

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// log of a rotation matrix (pinocchio::log3), rad.
Vec3 log3(const Mat3& R);

}  // namespace armm
