"""The policy pyfunc's request reading (truckvla.serving): a window as ingest builds it becomes the
backbone's images and history and the eval stage's noise; bad input is refused naming the field."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from truckvla.evaluation import window_noise
from truckvla.serving import HISTORY, IMAGE_COLUMNS, RequestError, read_request

SIZE = (96, 128)
HISTORY_ERROR = r"row 0 column history: expected 16 finite poses"


def jpeg(value: int) -> bytes:
    ok, data = cv2.imencode(".jpg", np.full((*SIZE, 3), value, np.uint8))
    assert ok
    return data.tobytes()


def request(rows: int = 1, **columns) -> pd.DataFrame:
    history = [[-0.1 * (15 - i) * 10.0, 0.0, 0.0] for i in range(16)]
    row = {**{c: jpeg(10 * j) for j, c in enumerate(IMAGE_COLUMNS)}, HISTORY: history}
    return pd.DataFrame([row] * rows).assign(**columns)


def test_a_request_reads_as_images_history_and_the_eval_noise_of_its_rows():
    images, history, noise = read_request(request(3, noise_seed=2, candidates=4), SIZE)
    assert images.shape == (3, 16, *SIZE, 3) and images.dtype == np.uint8
    assert abs(int(images[0, 3, 0, 0, 0]) - 30) <= 2  # camera-major column order, JPEG-rounded
    assert history.shape == (3, 16, 3) and history[0, 0, 0] == pytest.approx(-15.0)
    assert noise.shape == (3, 4, 64, 2)
    for row in range(3):  # a row's noise index defaults to its position, as in the eval test set
        assert torch.equal(noise[row], window_noise(2, row, 4))
    _, _, picked = read_request(request(1, noise_index=7), SIZE)
    assert torch.equal(picked[0], window_noise(0, 7, 1))


def test_an_image_can_be_a_file_path(tmp_path):
    frame = request()
    path = tmp_path / "frame.jpg"
    path.write_bytes(frame.loc[0, IMAGE_COLUMNS[5]])
    by_path = frame.astype(object)
    by_path.at[0, IMAGE_COLUMNS[5]] = str(path)
    assert np.array_equal(read_request(by_path, SIZE)[0], read_request(frame, SIZE)[0])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.drop(columns=["front_tele_3"]), r"missing columns \['front_tele_3'\]"),
        (lambda f: f.assign(history=[[[0.0, 0.0, 0.0]] * 15]), HISTORY_ERROR),
        (lambda f: f.assign(history=[[[np.nan, 0.0, 0.0]] * 16]), HISTORY_ERROR),
        (lambda f: f.assign(cross_left_0=[b"not a jpeg"]), r"column cross_left_0: not a decodable image"),
        (lambda f: f.assign(cross_left_1=[3.5]), r"row 0 column cross_left_1: expected JPEG bytes or a file"),
        (lambda f: f.assign(cross_left_2=["/no/such.jpg"]), r"row 0 column cross_left_2: cannot read image"),
        (lambda f: f.assign(noise_index=[-1]), r"row 0 column noise_index: must be >= 0"),
        (lambda f: f.assign(noise_seed=[1.5]), r"row 0 column noise_seed: expected an integer"),
        (lambda f: f.iloc[:0], r"no rows"),
    ],
)
def test_a_bad_request_names_the_field_and_the_fix(change, message):
    with pytest.raises(RequestError, match=message):
        read_request(change(request()), SIZE)


def test_candidates_must_agree_across_rows():
    with pytest.raises(RequestError, match=r"candidates: K must be the same integer >= 1 on every row"):
        read_request(request(2, candidates=[1, 16]), SIZE)
