"""Test media the device-app tests write themselves: a small video and a folder of images."""
import os

import cv2
import numpy as np


def frame_image(index: int, width: int = 160, height: int = 120) -> np.ndarray:
    """A BGR image whose grey level right of the label encodes `index` (survives lossy video coding)."""
    image = np.full((height, width, 3), (index * 8) % 256, np.uint8)
    cv2.putText(image, str(index % 100), (2, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
    return image


def level(image: np.ndarray) -> int:
    """The index-encoding grey level of an image written by `frame_image` (0..255)."""
    return int(round(float(image[:, 60:].mean())))


def write_video(path: str, frames: int, fps: float = 30.0, width: int = 160, height: int = 120) -> str:
    """Write an MJPG AVI of `frames` frames; returns the path."""
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened(), "OpenCV cannot write MJPG AVI here"
    for index in range(frames):
        writer.write(frame_image(index, width, height))
    writer.release()
    return path


def write_images(folder: str, frames: int, width: int = 160, height: int = 120) -> str:
    """Write `frames` PNGs named so that name order is frame order; returns the folder."""
    os.makedirs(folder, exist_ok=True)
    for index in range(frames):
        cv2.imwrite(os.path.join(folder, f"img_{index:04d}.png"), frame_image(index, width, height))
    return folder
