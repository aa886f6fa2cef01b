"""flightstack: finite-time formation tracking with collision avoidance for quadrotor swarms.

Control core: Y. Huang, W. Liu, B. Li, Y. Yang, B. Xiao, "Finite-time formation tracking
control with collision avoidance for quadrotor UAVs", J. Franklin Inst. (2020),
doi:10.1016/j.jfranklin.2020.01.014.
"""

__version__ = "0.1.0"
