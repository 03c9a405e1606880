"""A plain DDPG from TorchRL's parts, plugged into tb3nav's one loop through the Algorithm interface.

    PYTHONPATH=docs/snippets tb3nav-train 'hydra.searchpath=[file://docs/snippets/conf]' algo=plain_ddpg

(tests/test_snippets.py trains it for a few hundred env steps.)
"""
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, AdditiveGaussianModule, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate
from tb3nav.platform.algorithm import Algorithm

class PlainDDPG(Algorithm):
    updates_per_env_step, prefill_steps = 1.0, 1000
    optimizer_state_keys = ("optim",)  # what a warm start (train.init_from) takes only with init_optimizers

    def __init__(self, cfg, env, device):
        obs, act = env.observation_spec["observation"].shape[-1], env.action_spec_unbatched.shape[-1]
        actor = MLP(in_features=obs, out_features=act, num_cells=[256, 256], activation_class=torch.nn.ReLU)
        self.actor = TensorDictModule(torch.nn.Sequential(actor, torch.nn.Tanh()), ["observation"], ["action"])
        critic = ValueOperator(MLP(in_features=obs + act, out_features=1, num_cells=[256, 256]),
                               in_keys=["observation", "action"])
        self.loss = DDPGLoss(self.actor, critic, delay_value=True)
        self.loss.make_value_estimator(gamma=cfg.gamma)
        self.target = SoftUpdate(self.loss, tau=0.005)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.explore = TensorDictSequential(self.actor, AdditiveGaussianModule(
            env.action_spec_unbatched, sigma_init=0.1, sigma_end=0.1))
        self.buffer_size, self.batch_size = cfg.replay_size, cfg.batch_size

    def make_replay_buffer(self):  # the loop extends it with [N, T] batches
        return TensorDictReplayBuffer(storage=LazyTensorStorage(self.buffer_size, ndim=2), batch_size=self.batch_size)

    collect_policy = property(lambda self: self.explore)
    eval_policy = property(lambda self: self.actor)

    def update(self, batch):
        losses = self.loss(batch)
        self.optim.zero_grad()
        (losses["loss_actor"] + losses["loss_value"]).backward()
        self.optim.step()
        self.target.step()
        return {"loss_actor": losses["loss_actor"].item(), "loss_value": losses["loss_value"].item()}

    def state_dict(self):
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict()}

    def load_state_dict(self, state):
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])

def build(cfg, env, device):
    return PlainDDPG(cfg, env, device)
