from collections.abc import Sequence

def send_all(
    fds: Sequence[int], data: bytes | bytearray | memoryview, /
) -> list[tuple[int, int]]: ...
