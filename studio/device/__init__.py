"""Deployment on a PI controller (E-517, E-727, E-712 class) through PI's PIPython client.

The controller's wave generator plays a voltage table and its data recorder captures the
response; the studio drives both over GCS (PI's ASCII command set):

- :mod:`studio.device.spec`       the problem's ``[device]`` section (ids, rates, limits)
- :mod:`studio.device.simulator`  a GCS controller simulator with the problem's stage behind it
- :mod:`studio.device.server`     that simulator as a TCP server on loopback (``studio device-sim``)
- :mod:`studio.device.session`    a connected controller: upload, play, record, leave it safe
- :mod:`studio.device.deploy`     ``studio device identify|play|learn``
"""
