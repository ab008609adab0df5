"""The compiled PPO update chains and critic forward pass of aope_trainer.ppo.update (sources: aope_trainer/ppo/src;
the GIL is released while a call runs). Arrays are float32 or float64 (all one dtype, after params[0]), int64 for
plan and actions, C-contiguous; params, exp_avgs, exp_avg_sqs (weight and bias of 3 layers, PyTorch layout) and
record (values) are updated in place. A mismatch raises ValueError naming the array before anything changes."""

import numpy as np

def critic_chain(params: list[np.ndarray], exp_avgs: list[np.ndarray], exp_avg_sqs: list[np.ndarray],
                 adam_steps: int, lr: float, beta1: float, beta2: float, eps: float, inputs: np.ndarray,
                 plan: np.ndarray, returns: np.ndarray, vf_coef: float, record: np.ndarray,
                 kernels: str = "auto") -> None:
    """Every step of a critic's plan (forward, loss vf·MSE(V, C), backward, Adam); record[s] gets V of step s."""

def actor_chain(params: list[np.ndarray], exp_avgs: list[np.ndarray], exp_avg_sqs: list[np.ndarray],
                adam_steps: int, lr: float, beta1: float, beta2: float, eps: float, inputs: np.ndarray,
                plan: np.ndarray, masks: np.ndarray, actions: np.ndarray, old_log_probs: np.ndarray,
                advantages: np.ndarray, clip: float, ent_coef: float, record: np.ndarray,
                kernels: str = "auto") -> None:
    """Every step of an actor's plan (forward, clipped surrogate − ent_coef·entropy of the masked policy, backward,
    Adam); record[s] gets the ratios ρ of step s."""

def critic_values(params: list[np.ndarray], inputs: np.ndarray, values: np.ndarray, kernels: str = "auto") -> None:
    """A critic's forward pass alone: values[r] = V(inputs[r]) (each row on its own: any split gives the same bits)."""

def best_kernels() -> str:
    """The kernels 'auto' picks on this CPU: 'avx2' (AVX2 and FMA) or 'portable'."""
