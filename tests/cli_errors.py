"""The check every bad-input CLI test makes: exit 2, one line naming the problem, nothing written."""

from diayn_warp.cli import main


def one_line_error(capsys, argv, tmp_path, monkeypatch) -> str:
  monkeypatch.chdir(tmp_path)
  assert main(argv) == 2, argv
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.startswith("diayn-warp: error: "), err
  assert list(tmp_path.iterdir()) == [], "a refused command wrote files"
  return err.removeprefix("diayn-warp: error: ")
