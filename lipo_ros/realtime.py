"""
Real-time scheduling shared by the 400 Hz loop and the runtime benchmark's reference loop.

ROS-free and tiny on purpose: the benchmark's bare reference loop must run exactly the
interpolator's schedule without loading rclpy.
"""

import os
import time
from typing import Optional


def set_fifo_priority(priority: int) -> Optional[str]:
    """Put the calling thread under SCHED_FIFO at ``priority``; return why not, or None."""
    try:
        # Applies to the calling thread only (Linux threads are scheduled as tasks).
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as error:
        return str(error)
    return None


def sleep_until_next_tick(deadline: float, period: float) -> float:
    """
    Sleep until ``deadline + period`` (time.monotonic) and return that as the new deadline.

    Absolute deadlines make a drift-free schedule, not a chain of relative sleeps. A caller
    more than a period behind (the machine stalled) is resynchronised to now instead of
    bursting the missed ticks.
    """
    deadline += period
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    elif delay < -period:
        deadline = time.monotonic()
    return deadline
