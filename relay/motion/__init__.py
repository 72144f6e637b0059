"""The simulated performer: BVH parsing, forward kinematics, walking and idle motion.

Pure: no I/O beyond reading the packaged recording, no clock, no asyncio.
"""

from relay.motion.performer import MOTIONS, Motion, Performer, Sample

__all__ = ["MOTIONS", "Motion", "Performer", "Sample"]
