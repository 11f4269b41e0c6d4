import subprocess
import sys

from torchrl_pcjepa.cli import main


def test_render_writes_a_png(tmp_path):
    out = tmp_path / "scan.png"
    assert main(["render", "tworoom", "pusht", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_stats_prints_our_numbers_beside_the_paper(capsys):
    assert main(["stats", "tworoom", "--frames", "20"]) == 0
    out = capsys.readouterr().out
    assert "| tworoom | 20 |" in out and "ground %" in out


def test_unknown_scene_is_named():
    r = subprocess.run([sys.executable, "-m", "torchrl_pcjepa.cli", "render", "pong"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "valid names" in r.stderr
