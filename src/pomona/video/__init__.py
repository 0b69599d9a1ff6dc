"""The video road (Apple3D): a phone video or an image folder of one tree in, every fruit counted
once, located in 3D, sized and graded out.

One module per stage, each with its own settings dataclass:

* :mod:`pomona.video.frames`: frames in (a video file or an image folder) and the camera's
  intrinsics (a file, EXIF, or none: SfM calibrates itself);
* :mod:`pomona.video.keyframes`: Apple3D's keyframe rule (dark, blurred and redundant frames out);
* :mod:`pomona.video.calibrate`: the focal length from ArUco markers when nothing else gives it;
* :mod:`pomona.video.sfm`: image orientation with pycolmap on the CPU (SIFT, sequential or
  exhaustive matching, incremental mapping);
* :mod:`pomona.video.scale`: metric scale and the world frame from ArUco markers, combined with
  :mod:`pomona.video.ball`'s from a reference ball;
* :mod:`pomona.video.associate`: each fruit's 2D instances joined across keyframes;
* :mod:`pomona.video.outline`: a fruit's sphere from the viewing cones of its outlines;
* :mod:`pomona.video.pairs`: two touching fruits merged into one track, two spheres fitted to its
  outlines jointly and its instances cut between them;
* :mod:`pomona.video.dense`: masked dense points of the fruit surfaces;
* :mod:`pomona.video.paper_spheres`: the paper's multi-sphere RANSAC and least-squares spheres
  on them (the baseline).

:mod:`pomona.pipelines.video` composes them.
"""
