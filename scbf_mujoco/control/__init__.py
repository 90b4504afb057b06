"""Controllers: the unicycle model, discrete CBFs, theta's layout, the stochastic CBF-MPC (21)
and its NLP, the policy sensitivity (34), bounded solves, code generation, and the
:class:`~scbf_mujoco.control.controller.Controller` protocol every controller satisfies."""
