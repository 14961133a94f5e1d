import time
from tests.test_publish import *

def test_x(connect):
    T=time.monotonic()
    def lap(m): print(f"{time.monotonic()-T:.3f} {m}")
    zcfg = fresh()
    with Publisher(zcfg, BOX, status=lambda: stats_msg().model_dump()) as pub:
        client = connect(zcfg); lap("conn")
        replies = list(client.get(f"{BASE}/status", timeout=2)); lap("get")
        assert pub.publish_stats(stats_msg()); lap("stats")
    lap("closed")
    def broken():
        raise RuntimeError("stats not ready")
    zcfg = fresh()
    with Publisher(zcfg, BOX, status=broken) as pub:
        lap("pub2")
        c=connect(zcfg); lap("conn2")
        replies = list(c.get(f"{BASE}/status", timeout=2)); lap("get2")
    lap("closed2")
