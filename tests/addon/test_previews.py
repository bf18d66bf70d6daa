"""PNG previews of the demo: the contact sheet and the PNG writer round trip."""
import zlib

import numpy as np

from sssr_addon import previews


def test_contact_sheet_layout_and_missing_tile():
    items = {k: np.full((4, 6, 3), i * 20, np.uint8) for i, row in enumerate(previews.SHEET) for k in row}
    items["roughness"] = np.full((4, 6), 99, np.uint8)  # grey previews are 2-D
    sheet = previews.contact_sheet(items, gap=2)
    assert sheet.shape == (2 * 4 + 2, 3 * 6 + 2 * 2, 3)
    assert np.all(sheet[0, 0] == items["combined"][0, 0]) and np.all(sheet[4:6, :] == 255)  # the gap
    assert np.all(sheet[6, 8] == 99)  # roughness: row 1, column 1
    del items["sssr_reflection"]
    assert previews.contact_sheet(items) is None


def test_png_writer_round_trip(tmp_path):
    img = (np.arange(5 * 7 * 3) % 256).astype(np.uint8).reshape(5, 7, 3)
    p = previews.write_png(tmp_path / "a.png", img)
    data = p.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    i, idat = 8, b""
    while i < len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        if data[i + 4:i + 8] == b"IDAT":
            idat += data[i + 8:i + 8 + n]
        i += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(5, 1 + 7 * 3)
    assert np.all(raw[:, 0] == 0)  # filter type none
    np.testing.assert_array_equal(raw[:, 1:].reshape(5, 7, 3), img)
