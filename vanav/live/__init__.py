"""vanav live: the navigation system on the vehicle (sources, the MEKF, sinks, recording).

Sources speak the sensors' own protocols (:mod:`vanav.live.a50`, :mod:`vanav.live.mav`); the
loop is :class:`vanav.live.runtime.LiveRuntime`; :mod:`vanav.live.devices` plays a mission
through simulated devices on 127.0.0.1 (``vanav live --replay``).
"""
