"""Train SB3 PPO on harvest/DataHarvesting-v0 for a few thousand steps, save model.zip.

pip install -c constraints.txt -e '.[sb3]'
python docs/examples/train_sb3.py --steps 4096 --out model.zip
harvest policy import --from sb3 model.zip --out sb3.safetensors --scenario preset:paper-4-targets
harvest evaluate --scenario preset:paper-4-targets --policy sb3.safetensors --attack uniform --epsilon 0.05 --summary
"""

import argparse

import gymnasium
from stable_baselines3 import PPO

import harvest_core.gym  # noqa: F401 - registers harvest/DataHarvesting-v0

parser = argparse.ArgumentParser()
parser.add_argument("--scenario", default="preset:paper-4-targets")
parser.add_argument("--steps", type=int, default=4096)
parser.add_argument("--horizon", type=int, default=30, help="training episode horizon (max_steps override)")
parser.add_argument("--out", default="model.zip")
args = parser.parse_args()

# Raw observations, no VecNormalize: `policy import` reads the network only (see its --help).
env = gymnasium.make("harvest/DataHarvesting-v0", scenario=args.scenario, max_steps=args.horizon)
model = PPO("MlpPolicy", env, n_steps=512, batch_size=128, seed=0, device="cpu", verbose=1)
model.learn(args.steps)
model.save(args.out)
print(f"saved {args.out}")
