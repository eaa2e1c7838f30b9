"""Universal Robots backend (CB3 3.x, e-Series 5.x, PolyScope X 10.x) on ur-rtde, in four parts:

  url     scheme `ur`: ur://HOST[:key=value,...], the options it takes, the confirmation for a real arm
  robot   URRobot, drivers.base.Robot: guarded joint moves, read-back, safety state, reconnect
  worker  the ur-rtde interfaces in worker processes, every call bounded, the link watchdog
  wire    pure-Python RTDE handshake and dashboard queries (also the loopback simulator's stream reader)
  errors  typed faults (HandshakeTimeout, ControlInUse, ...), all drivers.base errors

Importing this package imports none of them (nor ur-rtde): drivers.sim.ur_controller needs only wire.
"""
