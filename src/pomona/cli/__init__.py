"""The ``pomona`` command line (see :mod:`pomona.cli.main`)."""


def opencv_single_thread() -> None:
    """Run OpenCV on the calling thread only, for the RGB-D road's commands.

    The road calls OpenCV on small windows around each fruit, where OpenCV's thread pool costs
    more than it saves: on the 2-core reference machine the 3D stages of a Kinect v2 frame take
    about 250 ms with the pool and 140 ms without (``benchmarks/bench_rgbd.py`` measures with
    it off). Library users who drive ``process_frame`` themselves can call
    ``cv2.setNumThreads(1)`` the same way.
    """
    import cv2

    cv2.setNumThreads(1)
