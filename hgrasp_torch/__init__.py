"""hgrasp-torch: hierarchical reinforcement learning of multiple grasping strategies.

Subpackages (see README's architecture section):

- ``models``       per-grasp-type GP return models and the uncertain-input predictive layer
- ``acquisition``  upper-level objectives (UCB, epsilon-greedy, BoTorch analytic, collision)
- ``policies``     contextual Gaussian policies, episodic contextual REPS and RWR
- ``perception``   point clouds, batched ICP, contact database, grasp-location search
- ``kinematics``   robot descriptions on pytorch-kinematics, IK, trajectories, collision cost
- ``sim``          PyBullet scene, camera, objects, rollouts, grasp quality, demonstrations
- ``learning``     the hierarchical learner (Algorithm 2), run store, configuration
- ``viz``          Rerun logging and plots
"""

__version__ = "0.1.0"
