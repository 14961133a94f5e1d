"""``appliance display``: the operating-room monitor.

A gateway subscribes to the daemons over Zenoh (:mod:`.hub`) and serves a web page (static
files in ``static/``, plain JavaScript) over one WebSocket per browser (:mod:`.server`):
every rendered view live and newest-wins, the 3D poses as numbers, the trainee's running
score (:mod:`.session_feed`), the box's health, and for operators the viewpoint, moved by
dragging (:mod:`.orbit`). :mod:`.protocol` is what the page and the gateway say to each
other; :mod:`.access` who may do what.
"""
