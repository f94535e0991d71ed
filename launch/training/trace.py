"""A per-rank timeline of a few training steps, recorded from outside the model and the runner.

    tracer = Tracer(rank, device)
    with tracer.attached(model):          # hooks on model.branches[i] / model.fusion, the optimizer, wire
        for step in (3, 4):
            with tracer.step(step):
                ...one training step...
    tracer.write(folder)                  # folder/trace-rank{r}.json (Chrome trace)

Spans: each branch's forward and backward, the fusion's forward and the fusion + loss backward, the loss,
every point-to-point message (the post of a send, the wait of a send or receive, with its peer), the
collectives of ``parallel_backbones.wire.Link``, the optimizer step and, in a training run
(:class:`RunTrace`), the data wait (the loop's wait on the loader for the step's batch). A backward span
runs from the first gradient at the module's output to the last gradient accumulated into its parameters.
Times are host clocks on CPU and CUDA events on a CUDA device (resolved once, when written); the host
clock is ``CLOCK_MONOTONIC``, shared by the ranks of one machine. The JSON loads in Perfetto and
``chrome://tracing``; ``launch.training.gantt`` draws one step of every rank. docs/distributed.md.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from data.atomic import atomic_write_text

__all__ = ["Tracer", "Span", "RunTrace", "parse_trace_steps"]


@dataclass
class Span:
    """One timed interval: ``name`` (``branch 0 forward``), ``cat`` (a colour of the chart), ``step``."""

    name: str
    cat: str
    step: int
    start: Any  # host seconds, or a CUDA event
    end: Any = None
    args: dict[str, Any] = field(default_factory=dict)


def parse_trace_steps(text: str | Sequence[int]) -> list[int]:
    """``"3,4"`` or ``"3-5"`` (1-based optimizer steps) -> ``[3, 4]`` / ``[3, 4, 5]``; ``""`` -> ``[]``.

    :raises ValueError: anything else (the message names the accepted forms)."""
    if not isinstance(text, str):
        return sorted({int(s) for s in text})
    out: set[int] = set()
    try:
        for part in (p.strip() for p in text.split(",") if p.strip()):
            a, _, b = part.partition("-")
            out.update(range(int(a), int(b or a) + 1))
    except ValueError:
        raise ValueError(f"train.trace_steps={text!r}: give step numbers like 3,4 or a range 3-5") from None
    if any(s < 1 for s in out):
        raise ValueError(f"train.trace_steps={text!r}: steps count from 1")
    return sorted(out)


class Tracer:
    """Spans of one rank. ``device``: CUDA events on a CUDA device, host clocks otherwise."""

    def __init__(self, rank: int, device: torch.device) -> None:
        self.rank, self.device = rank, device
        self.cuda = device.type == "cuda"
        self.spans: list[Span] = []
        self.current: int | None = None  # the traced step, None between traced steps
        self.last_end: Any = None
        self._open: dict[str, Span] = {}  # backward spans waiting for their last gradient
        self._accumulated: set[str] = set()
        self._open_forward: dict[str, int] = {}
        if self.cuda:
            torch.cuda.synchronize(device)
            self._anchor = (time.perf_counter(), self._event())

    # ------------------------------------------------------------------ clocks
    def _event(self) -> Any:
        ev = torch.cuda.Event(enable_timing=True)
        ev.record(torch.cuda.current_stream(self.device))
        return ev

    def now(self) -> Any:
        """A time stamp: host seconds, or a recorded CUDA event."""
        return self._event() if self.cuda else time.perf_counter()

    def _seconds(self, stamp: Any) -> float:
        if not self.cuda or isinstance(stamp, float):
            return float(stamp)
        host, ev = self._anchor
        return host + ev.elapsed_time(stamp) / 1000.0

    # ------------------------------------------------------------------ spans
    def begin(self, name: str, cat: str, **args: Any) -> Span | None:
        """Open a span in the traced step (``None`` outside one)."""
        if self.current is None:
            return None
        span = Span(name, cat, self.current, self.now(), args=args)
        self.spans.append(span)
        return span

    @staticmethod
    def finish(span: Span | None, stamp: Any) -> None:
        if span is not None:
            span.end = stamp

    @contextlib.contextmanager
    def span(self, name: str, cat: str, **args: Any) -> Iterator[None]:
        span = self.begin(name, cat, **args)
        try:
            yield
        finally:
            if span is not None:
                span.end = self.now()

    @contextlib.contextmanager
    def step(self, index: int, barrier: Callable[[], None] | None = None) -> Iterator[None]:
        """Trace step ``index``; ``barrier`` (every rank's) first aligns the ranks' step starts."""
        self.current = index
        if barrier is not None:  # ranks start the step together (outside the step's span)
            barrier()
        span = self.begin(f"step {index}", "step")
        try:
            yield
        finally:
            self._close_backwards()
            self.last_end = self.now()
            if span is not None:
                span.end = self.last_end
            self.current = None

    # ------------------------------------------------------------------ backward spans
    def _grad_arrived(self, key: str, name: str, forward: int) -> None:
        """The first gradient at the outputs of forward call ``forward`` of a module opens its backward
        span; gradients of a later forward that arrive before any parameter gradient was accumulated
        (one backward over several micro-batches) join the open span."""
        if self.current is None:
            return
        if key in self._open and (self._open_forward[key] == forward or key not in self._accumulated):
            self._open_forward[key] = forward
            return
        self._close(key)
        span = self.begin(name, "backward" if "fusion" not in name else "fusion")
        if span is not None:
            span.end = span.start
            self._open[key], self._open_forward[key] = span, forward

    def _param_done(self, key: str) -> None:
        if key in self._open:
            self._open[key].end = self.now()
            self._accumulated.add(key)

    def _close(self, key: str) -> None:
        self._open.pop(key, None)
        self._accumulated.discard(key)

    def _close_backwards(self) -> None:
        for key in list(self._open):
            self._close(key)

    # ------------------------------------------------------------------ hooks
    @contextlib.contextmanager
    def attached(self, model: nn.Module) -> Iterator[Tracer]:
        """Hooks on ``model.branches[i]`` and ``model.fusion`` (a model without them: on the whole model),
        every optimizer's step and ``parallel_backbones.wire.Link``; all removed on exit."""
        handles: list[Any] = []
        parts = _parts(model)
        for key, (module, label) in parts.items():
            handles += self._hook_module(key, module, label)
        from torch.optim.optimizer import register_optimizer_step_post_hook, register_optimizer_step_pre_hook

        box: dict[str, Span | None] = {}
        handles.append(register_optimizer_step_pre_hook(
            lambda *_: box.__setitem__("opt", self.begin("optimizer step", "optimizer"))))
        handles.append(register_optimizer_step_post_hook(lambda *_: self.finish(box.get("opt"), self.now())))
        try:
            with _traced_links(self):
                yield self
        finally:
            for h in handles:
                h.remove()

    def _hook_module(self, key: str, module: nn.Module, label: str) -> list[Any]:
        box: dict[str, Any] = {"calls": 0}
        cat = "fusion" if key == "fusion" else "forward"

        def pre(*_: Any) -> None:
            box["fwd"] = self.begin(f"{label} forward", cat)

        def post(_m: Any, _inp: Any, out: Any) -> None:
            self.finish(box.get("fwd"), self.now())
            back = f"{label} + loss backward" if key == "fusion" else f"{label} backward"
            box["calls"] += 1
            for t in _tensors(out):
                if t.requires_grad:
                    t.register_hook(
                        lambda g, k=key, n=back, c=box["calls"]: (self._grad_arrived(k, n, c), g)[1])

        handles = [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
        for p in module.parameters():
            if p.requires_grad:
                handles.append(p.register_post_accumulate_grad_hook(lambda _p, k=key: self._param_done(k)))
        return handles

    # ------------------------------------------------------------------ output
    def chrome_events(self) -> list[dict[str, Any]]:
        """The spans as Chrome-trace complete events (``ph = X``, microseconds), pid = rank."""
        if self.cuda:
            torch.cuda.synchronize(self.device)
        tid = {"step": 0, "data": 1}
        events: list[dict[str, Any]] = [
            {"ph": "M", "name": "process_name", "pid": self.rank, "args": {"name": f"rank {self.rank}"}},
            {"ph": "M", "name": "thread_name", "pid": self.rank, "tid": 0, "args": {"name": "step"}},
            {"ph": "M", "name": "thread_name", "pid": self.rank, "tid": 1, "args": {"name": "work"}},
        ]
        for s in self.spans:
            if s.end is None:
                continue
            t0, t1 = self._seconds(s.start), self._seconds(s.end)
            events.append({"ph": "X", "name": s.name, "cat": s.cat, "pid": self.rank,
                           "tid": tid.get(s.cat, 1), "ts": round(t0 * 1e6, 1),
                           "dur": round(max(t1 - t0, 0.0) * 1e6, 1),
                           "args": {"step": s.step, **s.args}})
        return events

    def write(self, folder: Path) -> Path:
        """``folder/trace-rank{rank}.json`` (written atomically) -> its path."""
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"trace-rank{self.rank}.json"
        clock = "cuda events" if self.cuda else "host perf_counter (CLOCK_MONOTONIC)"
        doc = {"traceEvents": self.chrome_events(), "displayTimeUnit": "ms",
               "otherData": {"rank": self.rank, "device": str(self.device), "clock": clock}}
        atomic_write_text(path, json.dumps(doc))
        return path


def _parts(model: nn.Module) -> dict[str, tuple[nn.Module, str]]:
    branches = getattr(model, "branches", None)
    fusion = getattr(model, "fusion", None)
    if not isinstance(branches, nn.ModuleList):
        return {"model": (model, "model")}
    parts = {f"branch{i}": (b, f"branch {i}") for i, b in enumerate(branches)}
    if isinstance(fusion, nn.Module):
        parts["fusion"] = (fusion, "fusion")
    return parts


def _tensors(out: Any) -> list[torch.Tensor]:
    if isinstance(out, torch.Tensor):
        return [out]
    if isinstance(out, (tuple, list)):
        return [t for o in out for t in _tensors(o)]
    return []


@contextlib.contextmanager
def _traced_links(tracer: Tracer) -> Iterator[None]:
    """``wire.Link``'s messages and collectives as spans while the context is open (the class's methods
    are wrapped and restored: the runner is not touched)."""
    from parallel_backbones import wire

    saved = {n: getattr(wire.Link, n) for n in ("isend", "irecv", "recv", "all_reduce")}

    def pending(p: Any, name: str, peer: int) -> Any:
        wait = p.wait

        def traced_wait() -> torch.Tensor:
            with tracer.span(name, "wait", peer=peer):
                return wait()

        p.wait = traced_wait
        return p

    def isend(self: Any, tensor: torch.Tensor, dst: int) -> Any:
        with tracer.span(f"send -> {dst}", "send", peer=dst, bytes=tensor.numel() * tensor.element_size()):
            p = saved["isend"](self, tensor, dst)
        return pending(p, f"wait send -> {dst}", dst)

    def irecv(self: Any, shape: Sequence[int], src: int, dtype: torch.dtype = torch.float32) -> Any:
        return pending(saved["irecv"](self, shape, src, dtype), f"wait recv <- {src}", src)

    def recv(self: Any, shape: Sequence[int], src: int, dtype: torch.dtype = torch.float32) -> Any:
        return irecv(self, shape, src, dtype).wait()

    def all_reduce(self: Any, tensor: torch.Tensor, group: Any = None) -> Any:
        with tracer.span("all_reduce", "collective", bytes=tensor.numel() * tensor.element_size()):
            return saved["all_reduce"](self, tensor, group)

    for name, fn in {"isend": isend, "irecv": irecv, "recv": recv, "all_reduce": all_reduce}.items():
        setattr(wire.Link, name, fn)
    try:
        with _traced_loss(tracer):
            yield
    finally:
        for name, fn in saved.items():
            setattr(wire.Link, name, fn)


@contextlib.contextmanager
def _traced_loss(tracer: Tracer) -> Iterator[None]:
    """``ModelLoss.__call__`` (the loss of every layout) as a ``loss`` span while the context is open."""
    from parallel_backbones.engine import ModelLoss

    saved = ModelLoss.__call__

    def call(self: Any, output: Any, target: torch.Tensor) -> Any:
        with tracer.span("loss", "loss"):
            return saved(self, output, target)

    ModelLoss.__call__ = call  # type: ignore[method-assign]
    try:
        yield
    finally:
        ModelLoss.__call__ = saved  # type: ignore[method-assign]


class RunTrace:
    """``train.trace_steps`` of a training run: each listed step of every rank is traced; after the last
    one every rank writes ``folder/trace-rank{r}.json`` and rank 0 draws ``folder/step.png`` (the last
    traced step). ``step(i)`` of an untraced step costs nothing."""

    def __init__(self, steps: list[int], model: Any, device: torch.device, folder: Path,
                 barrier: Callable[[], None] | None) -> None:
        import torch.distributed as dist

        self.steps, self.model, self.folder, self.barrier = steps, model, folder, barrier
        distributed = dist.is_available() and dist.is_initialized()
        self.rank = dist.get_rank() if distributed else 0
        self.tracer = Tracer(self.rank, device) if steps else None
        self._stack: contextlib.ExitStack | None = None
        self._index = 0
        self._data: tuple[Any, Any] | None = None  # the last batch's wait on the loader

    def batches(self, loader: Iterable[Any]) -> Iterator[Any]:
        """``loader``'s batches; when tracing, the wait for each one becomes the ``data wait`` span of the
        step that follows it."""
        if self.tracer is None:
            yield from loader
            return
        it = iter(loader)
        while True:
            t0 = self.tracer.now()
            try:
                batch = next(it)
            except StopIteration:
                return
            self._data = (t0, self.tracer.now())
            yield batch

    @classmethod
    def of(cls, text: str | Sequence[int], engine: Any, folder: Path) -> RunTrace:
        """From ``train.trace_steps`` and the run's engine (its ``model``, ``device``, ``synchronize``).

        :raises ValueError: ``text`` is not a list of steps (``parse_trace_steps``)."""
        steps = parse_trace_steps(text)
        if not steps:  # untraced: the engine is not looked at
            return cls([], None, torch.device("cpu"), folder, None)
        return cls(steps, getattr(engine, "model", None), engine.device, folder, engine.synchronize)

    def start(self, index: int) -> None:
        """Step ``index`` (1-based) begins: traced when listed (hooks on until :meth:`stop`)."""
        if self.tracer is None or index not in self.steps or self.model is None:
            return
        self._stack = contextlib.ExitStack()
        self._stack.enter_context(self.tracer.attached(self.model))
        self._stack.enter_context(self.tracer.step(index, self.barrier))
        self._index = index
        if self._data is not None:
            self.tracer.spans.append(Span("data wait", "data", index, *self._data))

    def stop(self) -> None:
        """The step that :meth:`start` began has ended (its optimizer step done)."""
        stack, self._stack = self._stack, None
        if stack is None:
            return
        stack.close()
        if self._index == self.steps[-1]:
            self.finish()

    def finish(self) -> None:
        """Write this rank's trace; rank 0 draws the chart once every rank has written."""
        assert self.tracer is not None
        self.tracer.write(self.folder)
        if self.barrier is not None:
            self.barrier()
        if self.rank == 0:
            from launch.training.gantt import draw_gantt, load_trace

            traces = [load_trace(p) for p in sorted(self.folder.glob("trace-rank*.json"))]
            draw_gantt(traces, self.steps[-1], self.folder / "step.png",
                       f"training step {self.steps[-1]} of every rank")
