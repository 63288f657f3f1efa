"""Control layer: MJX imitation env, LocoMuJoCo MimicReward, vmapped PPO, the Sec. 4.4 evaluator.

- ``sdo.control.env``:  ``ImitationEnv``, ``SDOParams``, ``PriorArrays``, ``ReferenceArrays``, ``EnvParams``,
  ``kinematic_reference``
- ``sdo.control.mimic``: ``mimic_reward``, ``max_mimic_reward``
- ``sdo.control.ppo``:  ``make_train``, ``train_many``, ``serialize_runner``, ``restore_runner``,
  ``policy_from_runner``
- ``sdo.control.evaluate``: ``evaluate``;  ``sdo.control.rollout_plot``: ``rollout``, ``plot_rollout``

Submodules are imported on use (they pull in jax and mujoco).
"""
