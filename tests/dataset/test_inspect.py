"""`armdata inspect`: before/after box plots (paper Figure 1) and the cleaning summary."""

from armdata.dataset.inspect import main


def test_inspect_writes_box_plots_and_a_summary_naming_dropped_channels(grasp_dataset, tmp_path, capsys):
    out = tmp_path / "inspect"
    assert main([str(grasp_dataset), f"--out={out}"]) == 0
    png = (out / "boxplots.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    text = (out / "summary.txt").read_text()
    printed = capsys.readouterr().out
    assert text in printed
    assert "3 dropped: tcp_acc.x, tcp_acc.y, tcp_acc.z" in text
    assert "missing" in text and "IQR outliers" in text and "kept, exempt from outlier rules" in text
    assert "NaN: 0" in text


def test_inspect_rejects_a_directory_that_is_not_an_armdata_dataset(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "armdata.json" in capsys.readouterr().err
