"""Device clients: ``dve tracker`` (6-DOF sources, Kalman filter) and ``dve haptic``
(its 1 kHz servo)."""
