"""The filter core the Kalman estimators are built from (crazyflie's ``kalman_core``): one
measurement model per file, each giving its innovation and ``P Hᵀ``, and one scalar update
(:mod:`.update`) that applies any of them, with the gate and the robust down-weighting written
once. Motion models are the other axis: the differential-drive model in
:mod:`augbot.estimators.differential_drive`, the constant-velocity (holonomic) one in
:mod:`augbot.estimators.holonomic`, the rigid body's pose in :mod:`augbot.estimators.rigid_body`;
:mod:`augbot.estimators.ekf` picks one of the first two (``motion_model``).
"""
