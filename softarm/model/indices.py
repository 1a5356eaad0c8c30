"""Layout of `Arm.vector`: the index constants every compiled kernel reads its parameters by.

A leaf module (it imports nothing from softarm), so that the kernels (`kinematics`,
`dynamics`, ...) and the `Arm` class that wraps them (`parameters`) both depend on it rather
than on each other. An N-section arm stacks N such rows, (N, N_PARAMS).
"""

__all__ = ["P_L0", "P_R", "P_M", "P_IXX", "P_IZZ", "P_K", "P_D", "P_G", "P_HA", "P_HB", "P_HG",
           "P_AEFF", "N_PARAMS"]

#: rest length L0 [m], actuator radius r [m], mass m [kg], inertias Ixx, Izz [kg m^2]
P_L0, P_R, P_M, P_IXX, P_IZZ = 0, 1, 2, 3, 4
#: per-actuator stiffness K_i [N/m] at P_K + i, i = 0, 1, 2
P_K = 5
#: per-actuator damping D_i [N s/m] at P_D + i
P_D = 8
#: gravity vector g [m/s^2] in the base frame at P_G + j
P_G = 11
#: Bouc-Wen alpha [N/m], beta [1/m], gamma [1/m]; piston (effective) area A_eff [m^2]
P_HA, P_HB, P_HG, P_AEFF = 14, 15, 16, 17
#: length of one section's row
N_PARAMS = 18
