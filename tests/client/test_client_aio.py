"""The asyncio flavour against the real in-process service (same rig as the synchronous tests)."""

from __future__ import annotations

import asyncio
import itertools
import math
import time

import pytest

import solenoid_client as sc
from solenoid_client.aio import AsyncClient
from solenoid_protocol import DriveMode, SetDrive

from .rig import Rig, wait_for


@pytest.fixture
def rig(request):
    r = Rig(request.node.name).start()
    yield r
    r.close()


def test_async_stream_commands_drive_and_service_going_away(rig):
    async def scenario() -> None:
        async with AsyncClient(rig.endpoint) as client:
            board = await client.wait_for_board("sn4242", timeout_s=15.0)
            assert client.boards == ("sn4242",)
            assert (await board.info()).serial_number == 4242
            seqs = []
            async with board.states(timeout_s=5.0) as stream:
                async for s in stream:
                    seqs.append(s.seq)
                    if len(seqs) == 30:
                        break
            assert all(b > a for a, b in itertools.pairwise(seqs))
            r = await board.set_current(0.05)
            assert r.command == "current"
            with pytest.raises(sc.CommandRejected, match="outside"):
                await board.set_current(rig.cfg.limits.current_a_max * 2)
            async with board.hold_current(0.06, period_s=0.05) as drive:
                async with board.states(timeout_s=5.0) as stream:
                    async for _ in stream:  # a controller loop, on the event loop
                        if drive.resends >= 3:
                            break
            assert wait_for(lambda: rig.commands(4242, SetDrive)[-1].drive_mode == DriveMode.OFF)
            assert any(math.isclose(c.current_setpoint_a, 0.06, abs_tol=2e-5) for c in rig.commands(4242, SetDrive))
            # the timeout and the end of a stream, as in the synchronous API
            stream = board.states(timeout_s=5.0)
            await stream.get()
            t0 = time.monotonic()
            await asyncio.to_thread(rig.svc.stop)
            with pytest.raises(sc.BoardOffline):
                while True:
                    await stream.get()
            assert time.monotonic() - t0 < 2.0

    asyncio.run(scenario())


class _StubBoard:
    """Just what AsyncStateStream needs of a Board, so the loop-side queue is tested without a network."""

    def __init__(self) -> None:
        from solenoid_client.stream import StateFanout

        self.name, self.online, self._fanout = "sn1", True, StateFanout("sn1")

    def _require_online(self) -> None:
        pass

    def _offline_message(self) -> str:
        return "board sn1 is not online"


def test_async_stream_timeout_order_and_close_without_a_network():
    from solenoid_client.aio import AsyncStateStream
    from solenoid_protocol import FrameLengthError
    from solenoid_protocol import payloads as pl

    good = pl.encode_state(pl.State(1, 5, 0, 0, *([0.0] * 9)))

    async def scenario() -> None:
        b = _StubBoard()
        s = AsyncStateStream(b, timeout_s=0.05, maxlen=2)  # type: ignore[arg-type]
        t0 = time.monotonic()
        with pytest.raises(sc.StateTimeout):
            await s.get()
        assert time.monotonic() - t0 >= 0.05
        loop = asyncio.get_running_loop()
        # fed from another thread, as Zenoh does
        await loop.run_in_executor(None, lambda: [b._fanout.deliver(good, "k") for _ in range(3)])
        await loop.run_in_executor(None, b._fanout.deliver, good[:10], "k")
        assert (await s.get()).seq == 5
        with pytest.raises(FrameLengthError):
            await s.get()
        assert s.dropped == 2  # maxlen 2: the first two of four were dropped
        s.close()
        assert [x async for x in s] == []

    asyncio.run(scenario())
