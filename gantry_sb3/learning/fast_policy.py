"""Numpy forward pass of SB3's MLP Q-network, for cheap single decisions.

For one observation and a 3x32 MLP, torch spends most of its ~40 µs per forward pass in
dispatch overhead; the same matrix products in numpy take ~7 µs. Training stays in torch.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

# ReLU's threshold as a float32 scalar: np.maximum then converts nothing (~0.1 µs a layer)
_ZERO = np.float32(0.0)

# A Linear layer of the plan: weight (in, out), bias, output buffer, activation after it
_Layer = tuple[np.ndarray, np.ndarray | None, np.ndarray, str | None]

# Activations with an exact, allocation-free numpy counterpart (applied in place).
_ACTIVATIONS: dict[type[nn.Module], str] = {
    nn.ReLU: "relu",
    nn.Tanh: "tanh",
    nn.Identity: "identity",
}


class NumpyQNetwork:
    """
    Forward pass of an MLP ``QNetwork`` (flattened Box observation, Linear layers and
    ReLU/Tanh activations) in numpy.

    On CPU the weights are views of the torch parameters, so in-place optimizer steps are
    seen without copying (``views_parameters``); ``refresh()`` re-binds (or, off-CPU, copies)
    them and must be called after anything that may replace the parameter tensors. Output
    buffers are preallocated per batch size: the returned array is only valid until the next
    call.

    :param q_net: the SB3 Q-network to mirror (see ``supports``)
    """

    def __init__(self, q_net: QNetwork) -> None:
        if not self.supports(q_net):
            raise ValueError(
                "NumpyQNetwork needs a Box observation, FlattenExtractor and Linear/ReLU/Tanh layers"
            )
        self.q_net = q_net
        self._layers = [m for m in q_net.q_net if isinstance(m, nn.Linear)]
        # Activation applied after each Linear layer (None: no activation follows it)
        self._acts: list[str | None] = []
        for module in q_net.q_net:
            if isinstance(module, nn.Linear):
                self._acts.append(None)
            else:
                self._acts[-1] = _ACTIVATIONS[type(module)]
        self.views_parameters = False
        # Per batch size: the input buffer and, per layer, (weight, bias, output buffer,
        # activation); built on first use, rebuilt after refresh()
        self._plans: dict[int, tuple[np.ndarray, list[_Layer]]] = {}
        self.refresh()

    @staticmethod
    def supports(q_net: QNetwork) -> bool:
        """Whether ``q_net`` is a plain MLP on a (non-image) Box observation."""
        space = q_net.observation_space
        if not isinstance(space, spaces.Box) or not isinstance(
            q_net.features_extractor, FlattenExtractor
        ):
            return False
        if q_net.normalize_images and is_image_space(space):
            return False
        modules = list(q_net.q_net)
        if (
            not modules
            or not isinstance(modules[0], nn.Linear)
            or not isinstance(modules[-1], nn.Linear)
        ):
            return False
        return all(isinstance(m, nn.Linear) or type(m) in _ACTIVATIONS for m in modules)

    def refresh(self) -> None:
        """Re-bind the weights to the current torch parameters."""
        self._weights: list[tuple[np.ndarray, np.ndarray | None]] = []
        for layer in self._layers:
            # .T of a C-contiguous (out, in) array: BLAS reads it transposed, no copy
            weight = layer.weight.detach().cpu().numpy().T
            bias = None if layer.bias is None else layer.bias.detach().cpu().numpy()
            self._weights.append((weight, bias))
        # .cpu().numpy() of a CPU tensor shares its memory; of any other, it is a copy
        self.views_parameters = all(
            p.device.type == "cpu" for layer in self._layers for p in layer.parameters()
        )
        self._plans.clear()

    def _plan(self, n: int) -> tuple[np.ndarray, list[_Layer]]:
        plan = self._plans.get(n)
        if plan is None:
            x = np.empty((n, self._layers[0].in_features), dtype=np.float32)
            layers = [
                (weight, bias, np.empty((n, layer.out_features), dtype=np.float32), act)
                for (weight, bias), layer, act in zip(
                    self._weights, self._layers, self._acts, strict=True
                )
            ]
            plan = self._plans[n] = (x, layers)
        return plan

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """
        :param obs: batch of observations, shape (n, *obs_shape)
        :return: Q-values, shape (n, n_actions); a reused buffer, valid until the next call
        """
        n = obs.shape[0]
        x, layers = self._plans.get(n) or self._plan(n)
        h = obs.reshape(n, -1)
        if h.dtype != np.float32 or not h.flags.c_contiguous:
            # Copy-cast into float32 like SB3's preprocess_obs (obs.float()), without allocating
            np.copyto(x, h, casting="unsafe")
            h = x
        for weight, bias, out, act in layers:
            # ndarray.dot is np.dot without its argument parsing (~0.15 µs a layer)
            h.dot(weight, out)
            if bias is not None:
                np.add(out, bias, out=out)
            if act == "relu":
                np.maximum(out, _ZERO, out=out)
            elif act == "tanh":
                np.tanh(out, out=out)
            h = out
        return h
