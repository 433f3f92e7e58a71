import numpy as np
import pytest
from PIL import Image

from nassd.data.io import (read_matrix, read_npy, read_pfm, read_png16, read_rgb, read_text_rows,
                           write_pfm, write_png16)


@pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
def test_pfm_round_trip(tmp_path, shape):
    array = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    write_pfm(tmp_path / "a.pfm", array)
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), array)


def test_pfm_rows_are_bottom_up_and_scale_sign_gives_byte_order(tmp_path):
    # Hand-made big-endian file (positive scale): rows stored bottom-up.
    rows_on_disk = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=">f4")
    (tmp_path / "be.pfm").write_bytes(b"Pf\n2 3\n1.0\n" + rows_on_disk.tobytes())
    expected = np.array([[5.0, 6.0], [3.0, 4.0], [1.0, 2.0]], dtype=np.float32)
    np.testing.assert_array_equal(read_pfm(tmp_path / "be.pfm"), expected)
    # Same values little-endian (negative scale).
    (tmp_path / "le.pfm").write_bytes(b"Pf\n2 3\n-1.0\n" + rows_on_disk.astype("<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "le.pfm"), expected)


def test_pfm_bad_files_raise_naming_the_file(tmp_path):
    write_pfm(tmp_path / "full.pfm", np.ones((4, 4), np.float32))
    data = (tmp_path / "full.pfm").read_bytes()
    (tmp_path / "cut.pfm").write_bytes(data[:-5])
    with pytest.raises(ValueError, match="cut.pfm.*truncated"):
        read_pfm(tmp_path / "cut.pfm")
    (tmp_path / "bad.pfm").write_bytes(b"P6\n4 4\n255\n" + bytes(48))
    with pytest.raises(ValueError, match="bad.pfm.*header"):
        read_pfm(tmp_path / "bad.pfm")
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        read_pfm(tmp_path / "missing.pfm")


def test_png16_round_trip_keeps_full_range(tmp_path):
    array = np.array([[0, 1, 256], [40000, 65535, 12345]], dtype=np.uint16)
    write_png16(tmp_path / "d.png", array)
    read = read_png16(tmp_path / "d.png")
    assert read.dtype == np.uint16
    np.testing.assert_array_equal(read, array)


def test_png16_rejects_8bit_and_truncated(tmp_path):
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(ValueError, match="rgb.png"):
        read_png16(tmp_path / "rgb.png")
    noise = np.random.default_rng(0).integers(0, 65535, (64, 64), dtype=np.uint16)
    write_png16(tmp_path / "d.png", noise)
    (tmp_path / "cut.png").write_bytes((tmp_path / "d.png").read_bytes()[:4000])
    with pytest.raises(ValueError, match="cut.png"):
        read_png16(tmp_path / "cut.png")


def test_truncated_image_and_npy_raise_naming_the_file(tmp_path):
    image = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    Image.fromarray(image).save(tmp_path / "im.jpg")
    (tmp_path / "cut.jpg").write_bytes((tmp_path / "im.jpg").read_bytes()[:300])
    with pytest.raises(ValueError, match="cut.jpg"):
        read_rgb(tmp_path / "cut.jpg")
    np.save(tmp_path / "a.npy", np.ones((10, 10), np.float32))
    (tmp_path / "cut.npy").write_bytes((tmp_path / "a.npy").read_bytes()[:150])
    with pytest.raises(ValueError, match="cut.npy"):
        read_npy(tmp_path / "cut.npy")
    with pytest.raises(ValueError, match="a.npy.*3-D"):
        read_npy(tmp_path / "a.npy", ndim=3)


def test_text_matrices(tmp_path):
    (tmp_path / "cam.txt").write_text("1 0 2\n0 1 3\n0 0 1\n")
    np.testing.assert_array_equal(read_matrix(tmp_path / "cam.txt", (3, 3)),
                                  [[1, 0, 2], [0, 1, 3], [0, 0, 1]])
    with pytest.raises(ValueError, match="cam.txt"):
        read_matrix(tmp_path / "cam.txt", (4, 4))
    (tmp_path / "short.txt").write_text("1 2 3\n4 5\n")
    with pytest.raises(ValueError, match="short.txt:2"):
        read_text_rows(tmp_path / "short.txt", 3)
    (tmp_path / "nan.txt").write_text("1 nan 0\n0 1 0\n0 0 1\n")
    assert np.isnan(read_text_rows(tmp_path / "nan.txt", 3)[0, 1])
    with pytest.raises(ValueError, match="non-finite"):
        read_matrix(tmp_path / "nan.txt", (3, 3))
