"""Sans-I/O decoders and encoders for the Axis Neuron Calc stream.

Nothing in this package does I/O, reads a clock or imports asyncio: bytes go in through
``receive_data()`` / ``receive_eof()`` and events come out of ``events_received()``.
"""
