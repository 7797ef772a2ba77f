"""TD3 on Ant-v5 (MuJoCo, the paper's own benchmark) with the settings of the TD3 paper (Fujimoto et al., 2018).

An episode ends when the torso leaves its healthy height (terminal) or after 1000 steps
(truncation). The 105-number observation includes the contact forces.

Needs MuJoCo: pip install 'td3_rl[mujoco]'.

    python recipes/td3_mujoco_ant.py                                 # 1M steps, seed 0
    python recipes/td3_mujoco_ant.py --seed 3 --total-steps 200000   # any option overrides
    python recipes/td3_mujoco_ant.py --help                          # every option, meaning, default

Results go to runs/mujoco_ant/seed<seed>/ (config.json, evaluations.csv, checkpoints/).
"""

from td3_rl import TD3Config
from td3_rl.cli import run_recipe

CONFIG = TD3Config(
    task="mujoco_ant",
    total_steps=1_000_000,
    init_random_steps=10_000,  # paper: 1e4 random steps for HalfCheetah and Ant
    # networks and optimisation: the paper's 400-300 MLPs, Adam 1e-3, batch 100
    hidden_sizes=(400, 300),
    lr_actor=1e-3,
    lr_critic=1e-3,
    batch_size=100,
    buffer_size=1_000_000,
    gamma=0.99,
    tau=0.005,
    # TD3's three changes to DDPG: twin critics (min of 2), target policy smoothing, delayed actor
    num_critics=2,
    policy_noise=0.2,
    noise_clip=0.5,
    policy_delay=2,
    exploration_noise=0.1,
    # the paper's protocol: 10 deterministic episodes every 5000 steps
    eval_every=5_000,
    eval_episodes=10,
)

if __name__ == "__main__":
    run_recipe(CONFIG, description=__doc__)
