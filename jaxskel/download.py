"""``jaxskel data cmu``: download CMU trials and their subjects' ASF files, resuming and verifying.

Files land in ``<dir>/<subject>/<subject>.asf`` and ``<dir>/<subject>/<trial>.amc``, the layout the
configs' ``data.cmu_dir`` expects. A partial download is kept as ``<file>.part`` and resumed with an
HTTP range request; a finished file is verified (its size against the server's, then parsed with the
package's ASF/AMC readers) before it is renamed into place, so a folder never holds a broken file.
"""

from __future__ import annotations

import re
import shutil
import urllib.error
import urllib.request
from pathlib import Path

from jaxskel.errors import InputError, JaxskelError

CMU_BASE_URL = "http://mocap.cs.cmu.edu/subjects"
_TRIAL = re.compile(r"^(\d{2,3})_(\d{2,3})$")
_CHUNK = 1 << 16


class DownloadError(JaxskelError):
    """A download failed (network error, wrong size, or a file that does not parse)."""


def trial_files(trial: str) -> tuple[str, str, str]:
    """(subject, asf name, amc name) of a trial name such as ``13_29``."""
    match = _TRIAL.match(trial)
    if not match:
        raise InputError(f"trial: expected a CMU trial name such as '13_29', got {trial!r}")
    subject = match.group(1)
    return subject, f"{subject}.asf", f"{trial}.amc"


def download_cmu(
    trials, target: str | Path, base_url: str | None = None, progress: bool = True, timeout: float | int = 60.0
) -> list[Path]:
    """Download ``trials`` into ``target``; files already present and valid are kept. Returns their paths."""
    base_url = (base_url or CMU_BASE_URL).rstrip("/")
    target = Path(target)
    done = []
    for trial in trials:
        subject, asf_name, amc_name = trial_files(trial)
        folder = target / subject
        folder.mkdir(parents=True, exist_ok=True)
        asf = _fetch(f"{base_url}/{subject}/{asf_name}", folder / asf_name, timeout, progress)
        amc = _fetch(f"{base_url}/{subject}/{amc_name}", folder / amc_name, timeout, progress)
        _verify(asf, amc)
        done += [asf, amc]
    return done


def _verify(asf: Path, amc: Path) -> None:
    from jaxskel import mocap

    try:
        mocap.read_amc(amc, mocap.read_asf(asf))
    except JaxskelError as err:
        bad = amc.with_suffix(amc.suffix + ".invalid")
        shutil.move(amc, bad)
        raise DownloadError(f"{amc}: downloaded file does not parse ({err}); kept as {bad.name}") from None


def _remote_size(url: str, timeout: float | int) -> int | None:
    request = urllib.request.Request(url, method="HEAD")
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            length = response.headers.get("Content-Length")
            return None if length is None else int(length)
    except (urllib.error.URLError, OSError) as err:
        raise DownloadError(f"{url}: {err}") from None


def _fetch(url: str, path: Path, timeout: float | int, progress: bool) -> Path:
    size = _remote_size(url, timeout)
    if path.is_file() and (size is None or path.stat().st_size == size):
        return path
    part = path.with_suffix(path.suffix + ".part")
    start = part.stat().st_size if part.is_file() else 0
    if size is not None and start > size:
        part.unlink()
        start = 0
    if size is None or start < size:
        headers = {"Range": f"bytes={start}-"} if start else {}
        try:
            with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout) as response:
                # A server that ignores the range sends the whole file (200, not 206): start over.
                mode = "ab" if start and response.status == 206 else "wb"
                with open(part, mode) as out:
                    while chunk := response.read(_CHUNK):
                        out.write(chunk)
        except (urllib.error.URLError, OSError) as err:
            raise DownloadError(f"{url}: {err} (partial file kept as {part.name}; run again to resume)") from None
    got = part.stat().st_size
    if size is not None and got != size:
        raise DownloadError(
            f"{url}: expected {size} bytes, got {got} (partial file kept as {part.name}; run again to resume)"
        )
    part.replace(path)
    if progress:
        print(f"downloaded {path}")
    return path
