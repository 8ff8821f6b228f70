"""n-step transitions from consecutive collector batches, for TD losses that bootstrap ``n`` steps ahead."""

from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.envs.transforms import MultiStepTransform

__all__ = ["END_KEYS", "NStepTransitions"]

END_KEYS = ("done", "terminated", "truncated")


class NStepTransitions:
    """Turns each collector batch (``[..., T]``, time last) into the n-step transitions it completes.

    TorchRL's :class:`~torchrl.envs.transforms.MultiStepTransform` does the work: it keeps the last ``n_steps``
    steps of every sub-env across batches, so even ``T = 1`` batches give full n-step returns, and it cuts a
    window at an episode's end. Each output transition ``t`` has ``("next", "reward")`` = the discounted sum of the
    window's rewards, ``"gamma"`` = ``gamma ** steps`` (the bootstrap's discount), and every other ``"next"`` entry
    from the window's last step. TorchRL leaves the end flags (``done``, ``terminated``, ``truncated``) at step
    ``t``'s; here they are moved to the window's last step too, so a window that ends in a terminal state does not
    bootstrap from it. The first ``n_steps`` batches complete nothing: ``None`` is returned for them.

    Why: one-step targets under an aliased grid state carry each state's error into its neighbours' values;
    n-step targets lean on the rewards actually collected (Sutton 1988; Peng and Williams' Q(lambda) is the
    trace version), so a self-loop such as waiting pays its step cost ``n`` times before it bootstraps.
    """

    def __init__(self, n_steps: int, gamma: float):
        self.transform = MultiStepTransform(n_steps, gamma)  # it checks n_steps (a positive int)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase | None:
        batch = batch.clone(False)
        following = batch.get("next")
        ends = [key for key in END_KEYS if key in following.keys()]
        for key in ends:  # a non-end copy, which MultiStepTransform gathers from the window's last step
            following.set(f"_{key}_at_end", following.get(key).clone())
        out = self.transform.inv(batch)
        if out is None:
            return None
        following = out.get("next")
        for key in ends:
            following.set(key, following.pop(f"_{key}_at_end"))
        return out

    def state_dict(self) -> dict:
        """The window of the last ``n_steps`` steps (for an exact resume)."""
        return {"window": self.transform._buffer}

    def load_state_dict(self, state: dict) -> None:
        self.transform._buffer = state.get("window")
