"""The recorded-video scenario: traces built from real video frames by real face detectors.

``Video-v0`` (:mod:`.scenario`) replays the bank shipped in ``data/``; importing this package or
making the env needs none of the ``video`` extra. Building a bank (:mod:`.builder`, the command
``offbench traces build-video``) runs OpenCV, dlib and YuNet and needs ``pip install
"offbench[video]"``. The pure parts, features (:mod:`.frames`), labels (:mod:`.labels`),
confidences (:mod:`.calibration`) and trace cutting (:mod:`.bank`), need only numpy and pandas.
"""
