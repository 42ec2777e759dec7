"""The paper's algorithm, one module per part, as pure computation.

``signal_model`` (10), (33), (34), (38); ``particle_filter`` (11)-(14), with ``resampling``,
``pf_kernels`` (its compiled rows), ``vmath`` (vectorisable log and exp) and ``jit_cache``;
``fusion`` (15); ``graph`` (9) and M; ``leader`` (8), (32); ``event_trigger`` (16), (17);
``consensus`` (18), (35); ``kinematics`` (3)-(7); ``state_estimator`` (pose and wheels to the
hand point); ``robot`` (Algorithm 1: :class:`RobotCore`, one tick as a pure step); ``gains``
(Theorem 1); ``metrics`` (36), (37).

Imports: :mod:`qbot_runtime.errors`, :mod:`qbot_runtime.ports` (its data types),
:mod:`qbot_runtime.config`, :mod:`qbot_runtime.comm`. No I/O, no clock of its own.
"""
