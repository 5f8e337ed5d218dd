"""Inverse-kinematics building blocks (thesis Chapter 4).

- :mod:`banach.kinematics.lie`: Rodrigues rotations (4.13), homogeneous matrices (4.7) and their
  SE(3) tangents (4.14)–(4.16), rotation-vector log/exp, the geodesic orientation error.
- :mod:`banach.kinematics.chain`: :class:`SerialChain` (forward kinematics, the 12-row output
  and its Jacobian from the tangents and by autodiff, the 6-D task form), the thesis's 8-axis
  arm (4.8)–(4.10), Table 4.1, planar 2-DoF arms, calibration perturbations.
- :mod:`banach.kinematics.urdf`: :func:`chain_from_urdf`, the serial chain between two links of
  a URDF robot description.
- :mod:`banach.kinematics.robots`: robot descriptions shipped as package data —
  :func:`panda` (Franka Emika Panda, 7 DoF, Apache-2.0).
"""

from banach.kinematics.chain import EIGHT_AXIS_ANGLES as EIGHT_AXIS_ANGLES
from banach.kinematics.chain import EIGHT_AXIS_AXES as EIGHT_AXIS_AXES
from banach.kinematics.chain import SerialChain as SerialChain
from banach.kinematics.chain import eight_axis_canonical as eight_axis_canonical
from banach.kinematics.chain import eight_axis_exact as eight_axis_exact
from banach.kinematics.chain import eight_axis_shifts as eight_axis_shifts
from banach.kinematics.chain import perturb as perturb
from banach.kinematics.chain import perturbed as perturbed
from banach.kinematics.chain import planar_2dof as planar_2dof
from banach.kinematics.chain import planar_critical_distance as planar_critical_distance
from banach.kinematics.chain import planar_jacobian as planar_jacobian
from banach.kinematics.chain import planar_position as planar_position
from banach.kinematics.chain import pose_output as pose_output
from banach.kinematics.chain import split_output as split_output
from banach.kinematics.lie import JOINT_TYPES as JOINT_TYPES
from banach.kinematics.lie import geodesic_angle as geodesic_angle
from banach.kinematics.lie import hat as hat
from banach.kinematics.lie import homogeneous as homogeneous
from banach.kinematics.lie import homogeneous_derivative as homogeneous_derivative
from banach.kinematics.lie import homogeneous_inverse as homogeneous_inverse
from banach.kinematics.lie import joint_tangent as joint_tangent
from banach.kinematics.lie import mat3 as mat3
from banach.kinematics.lie import matvec3 as matvec3
from banach.kinematics.lie import rodrigues as rodrigues
from banach.kinematics.lie import rotation_angle as rotation_angle
from banach.kinematics.lie import rotation_xyz as rotation_xyz
from banach.kinematics.lie import so3_exp as so3_exp
from banach.kinematics.lie import so3_log as so3_log
from banach.kinematics.lie import tangent_blocks as tangent_blocks
from banach.kinematics.lie import transport_tangent as transport_tangent
from banach.kinematics.lie import vee as vee
from banach.kinematics.robots import panda as panda
from banach.kinematics.urdf import SUPPORTED_JOINT_TYPES as SUPPORTED_JOINT_TYPES
from banach.kinematics.urdf import chain_from_urdf as chain_from_urdf
