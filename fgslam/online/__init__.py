"""Online mode: a stream of audio blocks in, a pose per completed round out (issue 8).

* :mod:`fgslam.online.source` -- audio sources (a recording played in real time or
  as fast as possible, a sound card through sounddevice) and the odometry stream;
* :mod:`fgslam.online.session` -- the incremental estimator: batch bootstrap, then
  one iSAM2 update per completed round;
* :mod:`fgslam.online.run` -- the loop composing source, streaming frontend and session.
"""
