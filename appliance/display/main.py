"""``appliance display``: run the gateway until SIGTERM / Ctrl-C (or ``duration``)."""
from __future__ import annotations

import asyncio
import faulthandler
import logging
import signal
import sys
from typing import TextIO

from aiohttp import web

from appliance.config import ApplianceConfig
from appliance.display.access import Access
from appliance.display.hub import client_of
from appliance.display.orbit import Orbit
from appliance.display.server import Gateway, tls_context
from appliance.errors import ConfigError
from appliance.publish.publisher import daemon_endpoints
from appliance.service.notify import Notifier, Watchdog

log = logging.getLogger(__name__)


def gateway_for(cfg: ApplianceConfig, endpoints: list[str] | None = None,
                env: dict[str, str] | None = None) -> Gateway:
    """The gateway a config describes (``endpoints`` overrides display.connect / zenoh.listen)."""
    d = cfg.display
    eps = list(endpoints or d.connect or daemon_endpoints(cfg.zenoh, "set display.connect or give --connect tcp/HOST:7447"))
    views = {vp.name: Orbit.from_eye(vp.eye, vp.target, vp.fov_deg) for vp in cfg.render.viewpoints}
    return Gateway(d, client_of(cfg.zenoh, eps), views, Access.from_config(d, env), resolve=cfg.resolve)


def page_url(cfg: ApplianceConfig, host: str, port: int) -> str:
    scheme = "https" if cfg.display.tls_certificate else "http"
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    shown = f"[{shown}]" if ":" in shown else shown
    return f"{scheme}://{shown}:{port}/?box={cfg.box}"


async def serve(cfg: ApplianceConfig, gw: Gateway, host: str, port: int, duration: float | None = None,
                out: TextIO = sys.stdout, stop: asyncio.Event | None = None) -> None:
    """Serve until ``stop`` is set, SIGTERM/SIGINT, or ``duration`` seconds."""
    ssl_ctx = tls_context(cfg.display, cfg.resolve)
    runner = web.AppRunner(gw.app(), access_log=None, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, host, port, ssl_context=ssl_ctx, reuse_address=True)
    try:
        await site.start()
    except OSError as exc:
        await runner.cleanup()
        raise ConfigError(f"display: cannot listen on {host}:{port}: {exc.strerror or exc}; choose another "
                          f"display.port (or --port) or stop what listens there (`ss -ltnp`)") from None
    bound = runner.addresses[0][1] if runner.addresses else port
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for s in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(s, stop.set)
        except (NotImplementedError, RuntimeError, ValueError):   # not the main thread
            pass
    notifier = Notifier()
    url = page_url(cfg, host, bound)
    print(f"display: {url}  (Zenoh {', '.join(gw.hub.endpoints)}; {gw.access.describe()})", file=out, flush=True)
    if not gw.loopback_only and not ssl_ctx:
        log.warning("display: serving %s:%d without TLS: tokens and frames cross the network in clear; "
                    "set display.tls_certificate and tls_private_key", host, bound)
    notifier.ready(f"serving {url}")
    watchdog = Watchdog(notifier)
    pets = loop.create_task(_pet(watchdog, gw)) if watchdog.enabled else None
    try:
        if duration:
            try:
                await asyncio.wait_for(stop.wait(), timeout=duration)
            except asyncio.TimeoutError:
                pass
        else:
            await stop.wait()
    finally:
        notifier.stopping("stopping")
        if pets is not None:
            pets.cancel()
        await runner.cleanup()
        notifier.close()


async def _pet(watchdog: Watchdog, gw: Gateway) -> None:
    """WATCHDOG=1 from the event loop itself: a loop that stops turning stops the pings."""
    while True:
        watchdog.maybe_ping()
        watchdog.notifier.status(f"{len(gw.clients)} browser(s); Zenoh {'connected' if gw.hub.connected else 'waiting'}; "
                                 f"boxes alive: {', '.join(b.name for b in gw.hub.boxes.values() if b.alive) or 'none'}")
        await asyncio.sleep(1.0)


def run(cfg: ApplianceConfig, endpoints: list[str] | None = None, host: str | None = None,
        port: int | None = None, duration: float | None = None) -> int:
    from appliance.logs import setup_logging

    setup_logging()
    faulthandler.register(signal.SIGUSR1)     # `kill -USR1 PID`: every thread's stack to stderr (the journal)
    gw = gateway_for(cfg, endpoints)
    asyncio.run(serve(cfg, gw, host or cfg.display.host, cfg.display.port if port is None else port, duration))
    return 0
