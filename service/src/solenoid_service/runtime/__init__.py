"""The service's I/O side: CAN buses (python-can), Zenoh, systemd, and the threads that run them.

Built on :mod:`solenoid_service.estimate`; never imports :mod:`solenoid_service.tools`.
"""
