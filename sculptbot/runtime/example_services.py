"""Three tiny services that exercise every part of the runtime; used by the tests, the benchmarks and the
runtime demo. They are also the shortest examples of how to write a service."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sculptbot.runtime import config_types
from sculptbot.runtime.schemas import Numbers, Tick, Total
from sculptbot.runtime.service import Endpoint, Input, Output, Queryable, Refused, Service


class Ticker(Service):
    """Publishes a Tick every `period_s`. Driven by the wall clock, so not replayable."""
    kind = "ticker"
    replayable = False

    @dataclass
    class Config:
        period_s: float = 0.1
        topic: str = "demo/ticks"

        def __post_init__(self):
            config_types.above(self, 0, "period_s")
            # A kilohertz at most (the FR3's own control rate, the arm's fastest state_period_s): faster only
            # floods the bus. An hour at most: a ticker silent for longer is a typo in the units.
            config_types.at_least(self, 0.001, "period_s")
            config_types.at_most(self, 3600.0, "period_s")

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.outputs = {"ticks": Output(self.config.topic, Tick)}
        self.tick_period_s = self.config.period_s
        self.count = 0

    def on_tick(self, ctx):
        self.count += 1
        ctx.publish("ticks", Tick(count=self.count, value=float(self.count)))


class Doubler(Service):
    """Doubles every tick it hears. A pure function of its inputs: replayable."""
    kind = "doubler"

    @dataclass
    class Config:
        factor: float = 2.0
        input_topic: str = "demo/ticks"
        output_topic: str = "demo/doubled"

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.inputs = {"ticks": Input(self.config.input_topic, Tick, handler=self.on_tick_message)}
        self.outputs = {"doubled": Output(self.config.output_topic, Tick)}

    def on_tick_message(self, ctx, msg: Tick):
        ctx.publish("doubled", Tick(count=msg.count, value=msg.value * self.config.factor))


class Adder(Service):
    """Answers sum queries; refuses empty or non-finite input with a clear error."""
    kind = "adder"

    @dataclass
    class Config:
        topic: str = "demo/sum"

    def __init__(self, config=None, name=None):
        super().__init__(config, name)
        self.queryables = {"sum": Queryable(Endpoint(self.config.topic, Numbers, Total), self.add)}

    def add(self, ctx, request: Numbers) -> Total:
        if request.values.size == 0:
            raise Refused("sum of an empty list requested")
        if not np.all(np.isfinite(request.values)):
            raise Refused("values contain NaN or infinity")
        return Total(total=float(request.values.sum()), count=int(request.values.size))
