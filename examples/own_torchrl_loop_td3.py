"""Your own TorchRL training loop (TD3) on a damaged Walker2D: scenario L3.

Only the environment comes from mmprl-rl: ``make_env("walker2d", scenario="L3")`` is a
plain TorchRL env (``DMControlWrapper`` around our dm_control domain) in which joint 3
(the left thigh) can only be commanded in [-0.01, 0.01] instead of [-1, 1] (paper Sec.
IV-B-2). Everything else is the user's: TorchRL's ``MLP`` networks, ``TD3Loss``,
``Collector``, replay buffer, Adam and ``SoftUpdate``, in the usual TD3 order (critic
every update, actor and targets every ``policy_delay`` updates; Fujimoto et al. 2018).

    python examples/own_torchrl_loop_td3.py                  # 100k frames (~45 min on 2 busy cores)
    python examples/own_torchrl_loop_td3.py --scenario H20   # any scenario name works
    python examples/own_torchrl_loop_td3.py --smoke          # seconds (the test suite)

It prints the evaluation distance of the trained policy, and checks the damage from the
physics: whatever the policy commands on joint 3, its motor torque stays within
0.01 x gear = 1 N m.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3Loss

from mmprl_rl import make_env


@dataclass(frozen=True)
class Args:
    scenario: str = "L3"
    seed: int = 0
    total_frames: int = 100_000
    frames_per_batch: int = 1000
    init_random_frames: int = 5_000
    updates_per_batch: int = 1000
    batch_size: int = 256
    buffer_size: int = 1_000_000
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    policy_delay: int = 2
    exploration_sigma: float = 0.1
    hidden: int = 256
    eval_steps: int = 1000


SMOKE = Args(total_frames=1_200, frames_per_batch=200, init_random_frames=400,
             updates_per_batch=40, batch_size=64, buffer_size=10_000, lr=1e-3, hidden=64,
             eval_steps=200)


def main(args: Args = Args()) -> dict:
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    # 1. The damaged robot, as a TorchRL env (the only mmprl-rl piece of this script).
    env = make_env("walker2d", scenario=args.scenario, seed=args.seed)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]

    # 2. The user's own networks: TorchRL MLPs, tanh-bounded actor (actions in [-1, 1]).
    actor = TensorDictModule(
        nn.Sequential(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[args.hidden] * 2,
                          activation_class=nn.ReLU), nn.Tanh()),
        in_keys=["observation"], out_keys=["action"])

    class QNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.mlp = MLP(in_features=obs_dim + act_dim, out_features=1,
                           num_cells=[args.hidden] * 2, activation_class=nn.ReLU)

        def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            return self.mlp(torch.cat([observation, action], dim=-1))

    qvalue = ValueOperator(QNet(), in_keys=["observation", "action"])
    exploration = TensorDictSequential(
        actor, AdditiveGaussianModule(spec=env.action_spec, sigma_init=args.exploration_sigma,
                                      sigma_end=args.exploration_sigma,
                                      annealing_num_steps=1))

    # 3. TD3 from TorchRL: twin critics, target policy smoothing, delayed targets.
    loss = TD3Loss(actor, qvalue, action_spec=env.action_spec, num_qvalue_nets=2)
    loss.make_value_estimator(gamma=args.gamma)
    target_update = SoftUpdate(loss, tau=args.tau)
    actor_opt = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=args.lr)
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=args.lr)

    # 4. Collector and replay buffer.
    collector = Collector(env, exploration, frames_per_batch=args.frames_per_batch,
                          total_frames=args.total_frames,
                          init_random_frames=args.init_random_frames,
                          auto_register_policy_transforms=False)
    buffer = ReplayBuffer(storage=LazyTensorStorage(args.buffer_size),
                          batch_size=args.batch_size)

    # 5. The loop.
    history: list[dict] = []
    updates = frames = 0
    start = time.perf_counter()
    for batch in collector:
        buffer.extend(batch.reshape(-1))
        frames += batch.numel()
        if len(buffer) < args.init_random_frames:
            continue
        critic_losses, actor_losses = [], []
        for _ in range(args.updates_per_batch):
            sample = buffer.sample()
            # The critic every update...
            critic_loss = loss.value_loss(sample)[0]
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()
            critic_losses.append(critic_loss.item())
            updates += 1
            # ...the actor and the targets every policy_delay updates.
            if updates % args.policy_delay == 0:
                actor_loss = loss.actor_loss(sample)[0]
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()
                target_update.step()
                actor_losses.append(actor_loss.item())
        row = {"frames": frames, "updates": updates,
               "loss_qvalue": float(np.mean(critic_losses)),
               "loss_actor": float(np.mean(actor_losses)),
               "train_reward": float(batch["next", "reward"].mean())}
        history.append(row)
        print(f"frames {row['frames']:>7}  updates {updates:>6}  loss_q {row['loss_qvalue']:.4f}"
              f"  loss_actor {row['loss_actor']:.3f}  reward/step {row['train_reward']:.3f}")
    collector.shutdown()

    # 6. Evaluate the deterministic policy and look at the damaged motor's torque.
    physics = env.physics  # TorchRL forwards attributes to the wrapped dm_control env
    torques = []  # joint torques of the six motors (qfrc_actuator of the joint dofs)

    def record(env_, td) -> None:
        torques.append(physics.data.qfrc_actuator[3:9].copy())

    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = env.rollout(args.eval_steps, actor, callback=record, break_when_any_done=True)
    commands = rollout["action"].numpy()
    torques = np.asarray(torques)
    distance = float(rollout["next", "x_position"][-1, 0] - rollout["x_position"][0, 0])
    result = {
        "args": asdict(args), "history": history, "updates": updates,
        "wall_time_s": time.perf_counter() - start,
        "ctrlrange": physics.model.actuator_ctrlrange.copy(),
        "gear": physics.model.actuator_gear[:, 0].copy(),
        "max_abs_command": np.abs(commands).max(axis=0),
        "max_abs_torque": np.abs(torques).max(axis=0),
        "eval_steps": int(rollout.numel()), "eval_distance": distance,
    }
    print(f"evaluation: {result['eval_steps']} steps, {distance:.2f} m")
    print("max |command| per joint:", np.round(result["max_abs_command"], 3))
    print("max |torque| (N m) per joint:", np.round(result["max_abs_torque"], 2))
    return result


def parse_args(argv: list[str] | None = None) -> Args:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="L3")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--total-frames", type=int, default=None)
    parser.add_argument("--smoke", action="store_true", help="a few seconds (the tests)")
    ns = parser.parse_args(argv)
    args = SMOKE if ns.smoke else Args()
    args = replace(args, scenario=ns.scenario, seed=ns.seed)
    if ns.total_frames is not None:
        args = replace(args, total_frames=ns.total_frames)
    return args


if __name__ == "__main__":
    main(parse_args())
