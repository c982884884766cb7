"""The firmware from pytest: its C tests, its error table, and checks on the cross-built ELF.

The C unit and fuzz tests run against the host HAL (``make -C firmware unit``); the chip build
cannot run here, so its ELF is checked statically: size limits, the reset layout, and that every
interrupt handler returns with ``mret``.
"""

from __future__ import annotations

import csv
import re
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parents[2] / "firmware"
ELF = FIRMWARE / "build" / "ch32" / "polarctl.elf"
CROSS = "riscv64-unknown-elf-"
FLASH_LIMIT = 64 * 1024  # CH32V203C8: 64 KB flash, 20 KB SRAM
RAM_LIMIT = 20 * 1024


def _make(*targets: str) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(
        ["make", "--no-print-directory", "-C", str(FIRMWARE), *targets],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, f"make {' '.join(targets)} failed:\n{out.stdout}\n{out.stderr}"
    return out


@pytest.fixture(scope="module")
def elf() -> Path:
    _make("all")
    assert ELF.is_file()
    return ELF


def _tool(name: str, *args: str) -> str:
    return subprocess.run(
        [CROSS + name, *args], capture_output=True, text=True, check=True, timeout=60
    ).stdout


@pytest.mark.slow
@pytest.mark.parametrize("target", ["unit", "unit-san"])
def test_c_unit_and_fuzz_tests_pass(target: str) -> None:
    out = _make(target)
    lines = out.stdout.strip().splitlines()
    closing = re.fullmatch(r"(\d+) passed, (\d+) failed", lines[-1])
    assert closing, f"no closing line in:\n{out.stdout}"
    assert closing.group(2) == "0", out.stdout + out.stderr
    # Every case in the three tables ran (a table dropped from the runner would pass silently).
    names = {line.split()[1] for line in lines if line.startswith(("ok ", "FAIL "))}
    assert {"fuzz_random_strings", "profile_matches_closed_form", "retried_move_runs_once"} <= names
    assert int(closing.group(1)) == len(names) >= 25
    assert "fuzz: 100000 strings + 2000 over-long lines" in out.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    ("target", "case"),
    [
        ("usb", "usb_enumerates_and_sends_the_banner_on_dtr"),
        ("step-timer", "step_timer_emits_the_closed_form_profile"),
        ("flash", "boot_tally_counts_from_one_on_either_erased_value"),
    ],
)
def test_chip_hal_against_register_models(target: str, case: str) -> None:
    # ch32/usb_cdc.c, step_timer.c and flash.c against the peripheral models in firmware/tests/*.cpp
    out = _make(target)
    lines = out.stdout.strip().splitlines()
    closing = re.fullmatch(r"(\d+) passed, (\d+) failed", lines[-1])
    assert closing and closing.group(2) == "0", out.stdout + out.stderr
    names = {line.split()[1] for line in lines if line.startswith(("ok ", "FAIL "))}
    assert case in names
    assert int(closing.group(1)) == len(names)


def _header_errors() -> dict[int, tuple[str, str]]:
    text = (FIRMWARE / "core" / "pf_errors.h").read_text()
    rows = re.findall(r'X\((\d+),\s*(\w+),\s*"([^"]*)"\)', text)
    return {int(code): (name, msg) for code, name, msg in rows}


def test_errors_csv_and_header_agree() -> None:
    with open(FIRMWARE / "errors.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == ["code", "name", "meaning"]
    csv_codes = {int(r["code"]): r["name"] for r in rows}
    header = _header_errors()
    assert len(csv_codes) == len(rows), "a code appears twice in errors.csv"
    assert {c: n for c, (n, _) in header.items()} == csv_codes
    for code, (name, msg) in header.items():
        # PROTOCOL.md §3: the text after err:N is the name in lower case with spaces
        assert msg == name.lower().replace("_", " "), code
    assert all(r["meaning"].strip() for r in rows)


def _size_by_section(elf: Path) -> dict[str, int]:
    sizes = {}
    for line in _tool("size", "-A", str(elf)).splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


@pytest.mark.slow
def test_cross_build_fits_the_chip(elf: Path) -> None:
    s = _size_by_section(elf)
    flash = sum(s.get(k, 0) for k in (".init", ".vector", ".text", ".data"))
    ram = sum(s.get(k, 0) for k in (".data", ".bss", ".stack"))
    assert flash <= FLASH_LIMIT and ram <= RAM_LIMIT, (flash, ram)
    # the .bin is the flash image from address 0: code, vectors and .data's initial values
    assert (elf.parent / "polarctl.bin").stat().st_size == flash
    out = _make("size")
    m = re.search(r"flash (\d+) of 65536 bytes .* RAM (\d+) of 20480 bytes", out.stdout)
    assert m and (int(m.group(1)), int(m.group(2))) == (flash, ram), out.stdout


def _symbols(elf: Path) -> dict[int, tuple[str, int]]:
    """Function address -> (name, size) from the symbol table."""
    table = {}
    for line in _tool("nm", "-S", "--defined-only", str(elf)).splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2] in "tT":
            table[int(parts[0], 16)] = (parts[3], int(parts[1], 16))
    return table


def _vector_entries(elf: Path) -> list[int]:
    """The 32-bit words of the .vector section, little-endian."""
    dump = _tool("objdump", "-s", "-j", ".vector", str(elf))
    words = []
    for line in dump.splitlines():
        m = re.match(r"\s*[0-9a-f]+ ((?:[0-9a-f]{8} ?){1,4})", line)
        if m:
            words += [int.from_bytes(bytes.fromhex(w), "little") for w in m.group(1).split()]
    return words


def _instructions(elf: Path, start: int, size: int) -> list[str]:
    dump = _tool(
        "objdump",
        "-d",
        f"--start-address={start:#x}",
        f"--stop-address={start + size:#x}",
        str(elf),
    )
    return [m.group(1) for m in re.finditer(r"^\s*[0-9a-f]+:\s+[0-9a-f]+\s+(\S+)", dump, re.M)]


def handlers_not_ending_in_mret(elf: Path) -> list[str]:
    """Names of the vector table's handlers that do not end in mret or contain a plain ret."""
    symbols = _symbols(elf)
    entries = _vector_entries(elf)
    assert entries, "no .vector section"
    bad = []
    # entry 0 holds the reset address (never returns); the rest are trap and interrupt handlers
    for addr in sorted({a for a in entries[1:] if a}):
        assert addr in symbols, f"vector entry {addr:#x} is not a function"
        name, size = symbols[addr]
        ops = _instructions(elf, addr, size)
        if not ops or ops[-1] != "mret" or "ret" in ops:
            bad.append(name)
    return bad


@pytest.mark.slow
def test_every_interrupt_handler_ends_in_mret(elf: Path) -> None:
    assert handlers_not_ending_in_mret(elf) == []
    names = {_symbols(elf)[a][0] for a in _vector_entries(elf)[1:] if a}
    assert {"tim3_handler", "usb_lp_handler", "default_handler"} <= names


@pytest.mark.slow
def test_mret_check_catches_a_handler_that_returns_with_ret(tmp_path: Path) -> None:
    # A handler built without the interrupt attribute, as upstream GCC builds the WCH-only one.
    src = tmp_path / "bad.c"
    src.write_text(
        "void plain(void) { }\n"
        "__attribute__((interrupt)) void good(void) { }\n"
        '__attribute__((section(".vector"), used)) void (*const vt[3])(void) = {0, good, plain};\n'
    )
    out = tmp_path / "bad.elf"
    subprocess.run(
        [
            CROSS + "gcc",
            "-march=rv32imac_zicsr",
            "-mabi=ilp32",
            "-Os",
            "-nostdlib",
            "-Wl,-e,good",
            "-o",
            str(out),
            str(src),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    assert handlers_not_ending_in_mret(out) == ["plain"]


def _chip_cflags() -> list[str]:
    """The compile flags of the chip build, as firmware/Makefile sets them."""
    out = _make("--eval=print-xcflags: ; @echo $(XCFLAGS)", "-s", "print-xcflags")
    return out.stdout.split()


def test_build_flags_reject_the_wch_fast_interrupt_attribute(tmp_path: Path) -> None:
    # with the build's own flags (not a copy of them): the WCH-only attribute is an error, the
    # standard one compiles
    flags = _chip_cflags()
    assert "-Werror=attributes" in flags
    results = {}
    for name, attr in (("fast", 'interrupt("WCH-Interrupt-fast")'), ("plain", "interrupt")):
        src = tmp_path / f"{name}.c"
        src.write_text(f"__attribute__(({attr})) void h(void);\nvoid h(void) {{ }}\n")
        results[name] = subprocess.run(
            [CROSS + "gcc", *flags, "-c", "-o", str(tmp_path / f"{name}.o"), str(src)],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=FIRMWARE,
        )
    assert results["fast"].returncode != 0 and "attribute" in results["fast"].stderr
    assert results["plain"].returncode == 0, results["plain"].stderr


def test_reset_jump_and_vector_table_layout(elf: Path) -> None:
    # address 0: the jump to the reset code; the table right after it, entry 0 = _start
    first = _instructions(elf, 0, 4)
    assert first == ["j"]
    entries = _vector_entries(elf)
    assert len(entries) >= 63
    nm = _tool("nm", "--defined-only", str(elf))
    assert re.search(r"^00000000 T _start$", nm, re.M) and entries[0] == 0
    headers = _tool("objdump", "-h", str(elf))
    vec = re.search(r"\.vector\s+[0-9a-f]+\s+([0-9a-f]+)", headers)
    assert vec and int(vec.group(1), 16) == 4
    # .bss and .stack take no room in the flash image (a loadable stack breaks flashers)
    assert re.search(r"\.stack\s+[0-9a-f]+\s+[0-9a-f]+[^\n]*\n\s+ALLOC\n", headers)


def _sections(elf: Path) -> dict[str, tuple[int, int, int]]:
    """Section name -> (size, VMA, LMA) from ``objdump -h``."""
    out = {}
    for m in re.finditer(
        r"^\s*\d+\s+(\S+)\s+([0-9a-f]+)\s+([0-9a-f]+)\s+([0-9a-f]+)",
        _tool("objdump", "-h", str(elf)),
        re.M,
    ):
        out[m.group(1)] = (int(m.group(2), 16), int(m.group(3), 16), int(m.group(4), 16))
    return out


def test_startup_symbols_bound_the_sections(elf: Path) -> None:
    # startup.S copies .data word by word from _data_lma to [_data_vma, _edata), zeroes
    # [_sbss, _ebss) and sets sp to _eusrstack: the symbols must be the sections' real bounds.
    sec = _sections(elf)
    sym = {}
    for line in _tool("nm", "--defined-only", str(elf)).splitlines():
        addr, _, name = line.split()
        sym[name] = int(addr, 16)
    size, vma, lma = sec[".data"]
    assert (sym["_data_vma"], sym["_edata"]) == (vma, vma + size)
    text_size, text_vma, _ = sec[".text"]
    # the initial values sit right after the code, inside the flash image (objdump gives an
    # empty section no load address of its own, so that one is compared only when it has bytes)
    assert sym["_data_lma"] == text_vma + text_size
    assert sym["_data_lma"] + size == (elf.parent / "polarctl.bin").stat().st_size
    assert size == 0 or lma == sym["_data_lma"]
    size, vma, _ = sec[".bss"]
    assert (sym["_sbss"], sym["_ebss"]) == (vma, vma + size)
    assert all(sym[k] % 4 == 0 for k in ("_data_vma", "_edata", "_data_lma", "_sbss", "_ebss"))
    stack_size, stack_vma, _ = sec[".stack"]
    assert sym["_eusrstack"] == stack_vma + stack_size == 0x2000_0000 + RAM_LIMIT
    assert sym["_ebss"] <= stack_vma
    # gp reaches .sdata/.sbss with 12-bit offsets: it sits 0x800 past the small-data start
    assert sym["__global_pointer$"] - 0x800 in range(sec[".data"][1], sec[".data"][1] + 0x800 + 1)


def test_size_check_fails_past_the_limit(elf: Path) -> None:
    # the same ELF against a 4 KB part: the build must refuse it
    out = subprocess.run(
        ["make", "--no-print-directory", "-C", str(FIRMWARE), "size", "FLASH_MAX=4096"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode != 0 and "firmware too big" in out.stderr


def _object_bytes(elf: Path, name: str) -> bytes:
    """A static object's bytes, read from the flash image at its address."""
    for line in _tool("nm", "-S", str(elf)).splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[3] == name:
            addr, size = int(parts[0], 16), int(parts[1], 16)
            return (elf.parent / "polarctl.bin").read_bytes()[addr : addr + size]
    raise AssertionError(f"{name} not in {elf}")


def test_usb_identity_matches_protocol(elf: Path) -> None:
    dev = _object_bytes(elf, "dev_desc")
    assert len(dev) == dev[0] == 18 and dev[1] == 1
    vid, pid = int.from_bytes(dev[8:10], "little"), int.from_bytes(dev[10:12], "little")
    protocol_md = (FIRMWARE / "PROTOCOL.md").read_text()
    assert f"**{vid:04X}:{pid:04X}**" in protocol_md  # the IDs the host discovers it by
    assert dev[16] == 3  # iSerialNumber: the UID string
    cfg = _object_bytes(elf, "cfg_desc")
    assert int.from_bytes(cfg[2:4], "little") == len(cfg)  # wTotalLength
    # walk the descriptors: every length field lands exactly on the next one
    found, i = [], 0
    while i < len(cfg):
        assert cfg[i] >= 2
        found.append(cfg[i : i + cfg[i]])
        i += cfg[i]
    assert i == len(cfg)
    interfaces = [d for d in found if d[1] == 4]
    endpoints = {d[2]: (d[3], int.from_bytes(d[4:6], "little")) for d in found if d[1] == 5}
    # CDC ACM with interface protocol 0 (PROTOCOL.md §6: no AT commands), then CDC data
    assert [(d[5], d[6], d[7]) for d in interfaces] == [(0x02, 0x02, 0x00), (0x0A, 0x00, 0x00)]
    assert endpoints == {0x81: (0x03, 8), 0x02: (0x02, 64), 0x82: (0x02, 64)}
