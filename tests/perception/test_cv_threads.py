"""OpenCV's thread count inside perception (perception/cv_threads.py)."""


import cv2
import numpy as np

from perception.cv_threads import opencv_single_threaded, stop_opencv_pool


def test_the_scope_sets_one_thread_and_restores_the_count():
    n0 = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        with opencv_single_threaded():
            assert cv2.getNumThreads() == 1
            with opencv_single_threaded():  # nested: one restore, by the outermost
                assert cv2.getNumThreads() == 1
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(n0)


def test_stopping_the_pool_keeps_the_count_and_leaves_a_scope_alone():
    n0 = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        cv2.GaussianBlur(np.zeros((480, 640), np.uint8), (5, 5), 0)  # may start the pool
        stop_opencv_pool()
        assert cv2.getNumThreads() == 2
        with opencv_single_threaded():
            stop_opencv_pool()  # inside a scope: nothing (the scope owns the count)
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(n0)
