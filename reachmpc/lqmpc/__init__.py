"""The seed's decentralised LQ MPC (section 2.3): the controller (``controller.LQMPC``), its QP in
sparse form for OSQP (``qp``) and condensed for DAQP (``condensed``), the compiled horizon rollout
with the exact ZOH (``rollout``), the QP data in one compiled pass (``assembly``) and the obstacle
half-planes (``obstacles``). docs/lqmpc.md."""
