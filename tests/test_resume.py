import numpy as np

from pipeline.core.resume import ItemCheckpoints


def test_resume_and_key_change(tmp_path):
    c = ItemCheckpoints(tmp_path / "ck", {"a": 1})
    assert c.resumed == 0
    c.save(0, x=np.arange(3))
    c.save(2, x=np.arange(4))
    c2 = ItemCheckpoints(tmp_path / "ck", {"a": 1})
    assert c2.resumed == 2 and c2.finished() == [0, 2] and c2.done(2) and not c2.done(1)
    np.testing.assert_array_equal(c2.load(2)["x"], np.arange(4))
    c3 = ItemCheckpoints(tmp_path / "ck", {"a": 2})  # other settings: start over
    assert c3.resumed == 0 and c3.finished() == []
    c3.clear()
    assert not (tmp_path / "ck").exists()


def test_unreadable_item_is_reported_and_redone(tmp_path, capsys):
    c = ItemCheckpoints(tmp_path / "ck", {"a": 1})
    for i in range(3):
        c.save(i, x=np.arange(i + 1))
    (tmp_path / "ck" / "000001.npz").write_bytes(b"PK\x03\x04 truncated")
    c2 = ItemCheckpoints(tmp_path / "ck", {"a": 1})
    assert c2.finished() == [0, 2] and c2.resumed == 2 and not c2.done(1)
    assert "000001.npz: unreadable checkpoint" in capsys.readouterr().err
