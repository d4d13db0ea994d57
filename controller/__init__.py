"""The real-time side of phrilab: admittance control, adaptation, subtask processing,
classifier inference, safety, robot drivers, the plant simulation, the loop and the wire.

Only numpy (and msgspec, for the wire's typed messages) is needed here; nothing in this
package imports `server` or `torch`.
"""

__version__ = "0.1.0"
