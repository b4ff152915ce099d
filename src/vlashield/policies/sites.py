"""Named *sites*: the layers of a policy the shield may read or write, and the hooks that do it.

A site names one residual stream (``expert.layer.3``, ``vision.out``, ...). Its read and write points
are module paths plus a hook kind, because in real VLAs they differ: SmolVLA never calls a decoder
layer's own ``forward``, so the residual stream after expert layer k is *read* as the input of layer
k+1's ``input_layernorm`` (a forward pre-hook) and *written* by adding to the output of layer k's ``mlp``
(the layer adds its residual afterwards). Hook kinds:

* ``"output"``: a forward hook on the module; reads / writes its output tensor.
* ``"input"``: a forward pre-hook; reads / writes its first positional argument.

Reading pools over tokens: the hooked tensor is ``(B, T, D)`` and a read keeps ``mean over T`` -> ``(B, D)``
(a ``(B, D)`` tensor is kept as is). Sites of the action expert fire once per denoising step; a read keeps
either the mean over the steps of one chunk (``step="mean"``) or the firing with index ``step`` (0 = the
first Euler step, from pure noise; -1 = the last). By default each firing is reduced at once into a copy,
so that later in-place edits by the model (SmolVLA's residual stream) cannot change it. A site marked
``stable`` (its tensor is never edited in place after the hook, as in TinyVLA's blocks) is kept by
reference and pooled once at the chunk's end, one reduction per site instead of one per firing; its
version counter is checked there, so a site wrongly marked stable is an error, not a silently edited read.

Writing adds ``delta`` to the hooked tensor: a tensor broadcastable to it (``(D,)``, ``(B, D)`` ->
``(B, 1, D)``, or ``(B, T, D)``), or a callable ``delta(h, step) -> tensor`` evaluated at every firing, at
every denoising step or only at the listed ``steps``. A zero delta leaves actions bit-identical.
All hook handles live in context managers that remove them on exit, exceptions included.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

__all__ = ["Capture", "HookPoint", "SiteHooks", "SiteSpec"]

HookKind = Literal["output", "input"]
Delta = torch.Tensor | Callable[[torch.Tensor, int], torch.Tensor]


@dataclass(frozen=True)
class HookPoint:
    module: str  # dotted path from the policy's root module, e.g. "model.expert.layers.3"
    kind: HookKind = "output"

    def __post_init__(self) -> None:
        if self.kind not in ("output", "input"):
            raise ValueError(f"hook kind must be 'output' or 'input', got {self.kind!r}")


@dataclass(frozen=True)
class SiteSpec:
    """One readable (and maybe writable) residual stream of width ``width``."""

    name: str
    read: HookPoint
    write: HookPoint | None
    width: int
    per_denoise_step: bool  # True for action-expert sites (fire num_steps times per chunk)
    description: str = ""
    stable: bool = False  # the read tensor is never edited in place after its hook: read by reference


@dataclass
class Capture:
    """Activations read during a ``SiteHooks.read`` block: one record per action chunk.

    ``records[i][site]`` is a ``(B, D)`` float32 CPU tensor for chunk i. Within a chunk each firing stays
    on the model's device: its token mean (a copy the model cannot edit later), or for a ``stable`` site
    the tensor itself and its version; the chunk's record is pooled from them and copied to the host once
    per site when the chunk finishes.
    """

    sites: tuple[str, ...]
    step: int | str = "mean"
    records: list[dict[str, torch.Tensor]] = field(default_factory=list)
    _pending: dict[str, list[torch.Tensor]] = field(default_factory=dict, repr=False)  # per firing
    _versions: dict[str, list[int]] = field(default_factory=dict, repr=False)  # stable sites' firings

    def latest(self) -> dict[str, torch.Tensor]:
        if not self.records:
            raise RuntimeError("no chunk was computed inside this read block yet")
        return self.records[-1]

    def stacked(self) -> dict[str, torch.Tensor]:
        """``(n_chunks, B, D)`` per site."""
        return {s: torch.stack([r[s] for r in self.records]) for s in self.sites}

    def _add(self, site: str, h: torch.Tensor, stable: bool = False) -> None:
        """One firing of ``site``, (B, T, D) or (B, D): kept as it is when ``stable`` (an inference
        tensor has no version to check: reduced like the others), else its token mean (a copy)."""
        h = h.detach()
        if stable and not h.is_inference():
            self._versions.setdefault(site, []).append(h._version)
        else:
            h = h.mean(dim=1) if h.dim() == 3 else h.clone()
        self._pending.setdefault(site, []).append(h)

    def _finish_chunk(self) -> None:
        record = {}
        for site in self.sites:
            pending = self._pending.get(site)
            if not pending:
                raise RuntimeError(f"site {site!r} did not fire during the chunk; is its hook point right?")
            kept = self._versions.get(site, [])
            if any(h._version != v for h, v in zip(pending, kept)):
                raise RuntimeError(
                    f"site {site!r} is marked stable but the model edited its tensor in place after the "
                    "hook: the read would not be what the hook saw (mark the site stable=False)"
                )
            chosen = pending if self.step == "mean" else [pending[int(self.step)]]
            pooled = torch.stack(chosen).float()  # (F, B, T, D) or (F, B, D)
            pooled = pooled.mean(dim=(0, 2)) if pooled.dim() == 4 else pooled.mean(0)
            record[site] = pooled.cpu()
        self.records.append(record)
        self._discard()

    def _discard(self) -> None:
        self._pending, self._versions = {}, {}


def _add(h: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    delta = delta.to(dtype=h.dtype, device=h.device)
    if h.dim() == 3 and delta.dim() == 2:
        delta = delta.unsqueeze(1)
    if delta.shape[-1] != h.shape[-1]:
        raise ValueError(f"delta width {delta.shape[-1]} does not match the site width {h.shape[-1]}")
    return h + delta


def _add_to(capture: Capture, spec: SiteSpec, h: torch.Tensor) -> None:
    """The read hook of ``spec``: one firing of its tensor ``h`` into ``capture``."""
    capture._add(spec.name, h, spec.stable)


class SiteHooks:
    """Installs read/write hooks on ``root`` for a fixed site table, and counts denoising steps."""

    def __init__(self, root: nn.Module, sites: dict[str, SiteSpec]):
        self.root, self.sites = root, sites
        self._captures: list[Capture] = []
        self._firings: dict[str, int] = {}
        for spec in sites.values():
            for point in (spec.read, spec.write):
                if point is not None:
                    self._module(point)  # fail early on a wrong path

    def _module(self, point: HookPoint) -> nn.Module:
        try:
            return self.root.get_submodule(point.module)
        except AttributeError as err:
            raise ValueError(
                f"hook point {point.module!r} does not exist in {type(self.root).__name__}"
            ) from err

    def spec(self, name: str) -> SiteSpec:
        if name not in self.sites:
            raise KeyError(f"unknown site {name!r}; valid sites: {', '.join(self.sites)}")
        return self.sites[name]

    # ------------------------------------------------------------------------------ chunk bookkeeping
    def start_chunk(self) -> None:
        self._firings = {}

    def discard_chunk(self) -> None:
        """Forget the reads of a chunk that was computed but not acted on (e.g. for a Jacobian)."""
        for capture in self._captures:
            capture._discard()

    def finish_chunk(self) -> None:
        for capture in self._captures:
            capture._finish_chunk()

    def _fire(self, key: str) -> int:
        index = self._firings.get(key, 0)
        self._firings[key] = index + 1
        return index

    # ------------------------------------------------------------------------------------ installing
    def _install(self, point: HookPoint, fn: Callable[[torch.Tensor], torch.Tensor | None]):
        module = self._module(point)
        if point.kind == "output":

            def out_hook(_m, _args, output):
                new = fn(output)
                return output if new is None else new

            return module.register_forward_hook(out_hook)

        def pre_hook(_m, args):
            new = fn(args[0])
            return None if new is None else (new, *args[1:])

        return module.register_forward_pre_hook(pre_hook)

    @contextmanager
    def read(self, names: Sequence[str], step: int | str = "mean") -> Iterator[Capture]:
        """Capture the pooled activations of ``names`` for every chunk computed inside the block."""
        if step != "mean" and not isinstance(step, int):
            raise ValueError(f"step must be 'mean' or an int, got {step!r}")
        specs = [self.spec(n) for n in names]
        capture = Capture(tuple(names), step)
        handles = []
        try:
            for spec in specs:
                handles.append(self._install(spec.read, functools.partial(_add_to, capture, spec)))
            self._captures.append(capture)
            yield capture
        finally:
            for handle in handles:
                handle.remove()
            if capture in self._captures:
                self._captures.remove(capture)

    @contextmanager
    def write(self, name: str, delta: Delta, steps: Sequence[int] | None = None) -> Iterator[None]:
        """Add ``delta`` to site ``name`` at every firing (or only at denoising ``steps``)."""
        spec = self.spec(name)
        if spec.write is None:
            raise ValueError(f"site {name!r} is read-only")
        if isinstance(delta, torch.Tensor) and delta.shape[-1] != spec.width:
            raise ValueError(
                f"delta for {name!r} must end in width {spec.width}, got shape {tuple(delta.shape)}"
            )
        chosen = None if steps is None else set(steps)

        def add(h):
            index = self._fire(name)
            if chosen is not None and index not in chosen:
                return None
            return _add(h, delta(h, index) if callable(delta) else delta)

        handle = self._install(spec.write, add)
        try:
            yield
        finally:
            handle.remove()
