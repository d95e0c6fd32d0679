"""`bikectl bench size`: where the firmware's flash and RAM go, per source module.

The firmware links with -flto, so the ELF's functions are not the source's (the control tick, most of the
app and the message handlers end up inside `main`) and the per-object sizes before the link say little.
The line table does: built once more with DWARF line information (-gdwarf-4 on the compile and the LTO
link; plain -g gives none with Debian's avr-gcc), every byte of code maps to the source line it came from,
inlined code included. The tree is built twice in a temporary copy, as is and with the debug information,
and the two programs must be byte-identical (.text and .data): the table is of the firmware that runs.

Attribution, in this order: a byte of .text with a line entry in the repository -> that file; else the
symbol covering it: a DWARF declaration in the repository (the tables, the .data initial values), an asm
label defined in the firmware's sources (the core's hand-written products in fixed.cpp), else the library
it is from by name (libgcc's soft-float and integer helpers, avr-libc) or the C runtime (vectors,
start-up). Code inlined from a header counts to the header's module (fixed.h's products inside the
fuzzy slices count to core/fixed). RAM: .data, .bss and .noinit symbols by their declaration.

A module is a source file's stem under its directory: firmware/src/telemetry.{h,cpp} -> `telemetry`,
firmware/core/fuzzy_q.{h,cpp} -> `core/fuzzy_q`, firmware/src/proto/* -> `proto`.

    python -c "from bikectl import bench_size as b; print(b.format_table(b.measure_size('uno')))"
"""
from __future__ import annotations

import re
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Optional

from elftools.elf.elffile import ELFFile

from bikectl import build as bbuild
from bikectl.errors import BikectlError

REPO_ROOT = bbuild.REPO_ROOT

# An extra PlatformIO script for the debug-information build: both the framework's and the project's
# environment compile with line information, and the LTO link emits it. Without variable tracking: with
# -mcall-prologues, avr-gcc 5.4's var-tracking left a dead `ret` after two tail jumps (4 B more .text), so the
# programs differed; the line table (all the attribution reads) does not need variable locations.
_DEBUG_FLAGS = ["-gdwarf-4", "-fno-var-tracking", "-fno-var-tracking-assignments"]
_DEBUG_SCRIPT = f'''Import("env", "projenv")
for e in (env, projenv):
    e.Append(CCFLAGS={_DEBUG_FLAGS!r}, LINKFLAGS={_DEBUG_FLAGS!r})
'''
_CLONE_SUFFIX = re.compile(r"(\.(lto_priv|constprop|part|isra|cold)\.\d+)+$")
_ASM_LABEL = re.compile(r'"\s*([A-Za-z_][A-Za-z0-9_]*):')
# library groups by symbol name (libgcc, avr-libc); the first match wins
_LIBRARY_GROUPS = [
    ("libgcc/avr-libc: soft float", re.compile(
        r"^__(add|sub|mul|div|neg|cmp|eq|ne|lt|le|gt|ge|unord)sf[23]|^__fp_|^__(fix|float)(uns|un)?(si|di|hi)sf|"
        r"^__fix(uns)?sf(si|di)|^__(add|mul|div)sf3x$|^(ldexp|frexp|floor|ceil|fabs|round|lround|trunc|"
        r"sqrt|modf|fmod|isnan|isinf|signbit)f?$")),
    ("libgcc: integer arithmetic", re.compile(
        r"^__(u?(mul|div|mod|divmod)[qhsd]i[34]|u?mulhisi3|usmulhisi3|muluhisi3|mulshisi3|mulsi3|"
        r"u?divmod[qhs]i4|[su]mul.*|tablejump.*|.*_tail|prologue_saves__|epilogue_restores__|"
        r"ashl|ashr|lshr|neg|cmpdi2|bswap)\w*")),
    ("avr-libc: memory, EEPROM, CRC", re.compile(r"^(mem\w+|str\w+|eeprom_\w+|__eer\w+|__eew\w+)|_crc_\w+")),
    ("C runtime: vectors, start-up, exit", re.compile(
        r"^(__vector\w*|__bad_interrupt|__vectors|__init|__ctors\w*|__dtors\w*|__do_\w+|_exit|exit|"
        r"__stop_program|__trampolines\w*|_GLOBAL__I_\w+)")),
]
_JUMP_TABLES = "switch jump tables (no symbol)"


class SizeError(BikectlError):
    pass


def module_of(path: str, root: Path = REPO_ROOT) -> Optional[str]:
    """The module of a source path (absolute, or relative to the project), None outside the firmware."""
    p = Path(path)
    try:
        rel = p.resolve().relative_to(root.resolve()) if p.is_absolute() else p
    except ValueError:
        return None
    parts = rel.parts
    if len(parts) < 3 or parts[0] != "firmware":
        return None
    if parts[1] == "src" and len(parts) > 3 and parts[2] == "proto":
        return "proto"
    if parts[1] == "src":
        stem = Path(parts[-1]).stem
        return stem[:-4] if stem.endswith("_avr") else stem   # hal.h + hal_avr.cpp: `hal`
    if parts[1] == "core":
        return "core/" + Path(parts[-1]).stem
    return None


def _library_group(name: str) -> str:
    for group, pat in _LIBRARY_GROUPS:
        if pat.search(name):
            return group
    return "other library code"


def _base_name(sym: str) -> str:
    return _CLONE_SUFFIX.sub("", sym)


class _Elf:
    """The ELF's sections, symbols and DWARF (line table, declarations) as attribution needs them."""

    def __init__(self, path: Path, root: Path):
        self.path, self.root = path, root
        self._f = open(path, "rb")
        self.elf = ELFFile(self._f)

    def close(self):
        self._f.close()

    def section(self, name):
        s = self.elf.get_section_by_name(name)
        return s

    def symbols(self):
        out = []
        tab = self.elf.get_section_by_name(".symtab")
        if tab is None:
            raise SizeError(f"{self.path} has no symbol table")
        for s in tab.iter_symbols():
            if s.name and s["st_info"]["type"] in ("STT_FUNC", "STT_OBJECT", "STT_NOTYPE") and \
                    isinstance(s["st_shndx"], int):
                sec = self.elf.get_section(s["st_shndx"])
                out.append((sec.name, s["st_value"], s["st_size"], s.name, s["st_info"]["type"]))
        return out

    def line_owner(self, text_size: int) -> List[Optional[str]]:
        """Per byte of .text: the source file (as the line table names it) of the line it came from."""
        owner: List[Optional[str]] = [None] * text_size
        dw = self.elf.get_dwarf_info()
        for cu in dw.iter_CUs():
            lp = dw.line_program_for_CU(cu)
            if lp is None:
                continue
            names = _file_names(lp, cu)
            prev = None
            for ent in lp.get_entries():
                st = ent.state
                if st is None:
                    continue
                if prev is not None:
                    for a in range(prev.address, min(st.address, text_size)):
                        if owner[a] is None:
                            owner[a] = names.get(prev.file)
                prev = None if st.end_sequence else st
        return owner

    def declarations(self):
        """Declaring file of functions and variables: by name (linkage and plain) and by address (a
        variable's DW_OP_addr location, a function's low_pc): internal-linkage names have no linkage name."""
        decl: Dict[str, str] = {}
        by_addr: Dict[int, str] = {}
        dw = self.elf.get_dwarf_info()
        for cu in dw.iter_CUs():
            lp = dw.line_program_for_CU(cu)
            names = _file_names(lp, cu) if lp is not None else {}
            for die in cu.iter_DIEs():
                if die.tag not in ("DW_TAG_variable", "DW_TAG_subprogram"):
                    continue
                f = die.attributes.get("DW_AT_decl_file")
                if f is None or f.value not in names:
                    continue
                for key in ("DW_AT_linkage_name", "DW_AT_MIPS_linkage_name", "DW_AT_name"):
                    a = die.attributes.get(key)
                    if a is not None:
                        decl.setdefault(a.value.decode(errors="replace"), names[f.value])
        for cu in dw.iter_CUs():   # definitions refer to their declaration (DW_AT_specification)
            lp = dw.line_program_for_CU(cu)
            names = _file_names(lp, cu) if lp is not None else {}
            for die in cu.iter_DIEs():
                if die.tag not in ("DW_TAG_variable", "DW_TAG_subprogram"):
                    continue
                addr = None
                loc = die.attributes.get("DW_AT_location")
                if die.tag == "DW_TAG_variable" and loc is not None and isinstance(loc.value, list) and \
                        len(loc.value) == 5 and loc.value[0] == 0x03:     # DW_OP_addr
                    addr = int.from_bytes(bytes(loc.value[1:5]), "little")
                    # 0: a variable without storage of its own (the link dropped it, or a reference the compiler
                    # folded: app::ctl), not one at flash address 0, where the vectors are
                    if addr == 0:
                        addr = None
                low = die.attributes.get("DW_AT_low_pc")
                if die.tag == "DW_TAG_subprogram" and low is not None:
                    addr = low.value
                if addr is None:
                    continue
                src = die
                for ref in ("DW_AT_specification", "DW_AT_abstract_origin"):
                    if "DW_AT_decl_file" not in src.attributes and ref in src.attributes:
                        src = src.get_DIE_from_attribute(ref)
                f = src.attributes.get("DW_AT_decl_file")
                if f is not None:
                    cu_names = names if src.cu is cu else (
                        _file_names(dw.line_program_for_CU(src.cu), src.cu))
                    if f.value in cu_names:
                        by_addr.setdefault(addr, cu_names[f.value])
        return decl, by_addr


def _file_names(lp, cu) -> Dict[int, str]:
    comp_dir = cu.get_top_DIE().attributes.get("DW_AT_comp_dir")
    comp_dir = comp_dir.value.decode(errors="replace") if comp_dir else ""
    dirs = [d.decode(errors="replace") for d in lp["include_directory"]]
    out = {}
    for i, fe in enumerate(lp["file_entry"], start=1):
        name = fe.name.decode(errors="replace")
        d = dirs[fe.dir_index - 1] if fe.dir_index > 0 else comp_dir
        p = name if name.startswith("/") else str(Path(d) / name)
        out[i] = p
    return out


def _asm_labels(root: Path) -> Dict[str, str]:
    """Labels defined in the firmware's inline and top-level asm -> the file that defines them."""
    labels = {}
    for p in sorted((root / "firmware").rglob("*")):
        if p.suffix in (".cpp", ".h", ".c", ".S") and p.is_file():
            for m in _ASM_LABEL.finditer(p.read_text(errors="replace")):
                if not m.group(1).isdigit():
                    labels.setdefault(m.group(1), str(p))
    return labels


def attribute(elf_path: Path, root: Path) -> dict:
    """Bytes of flash (code and constant data, the .data image) and static RAM per module of an ELF built
    with line information from the sources under root."""
    e = _Elf(Path(elf_path), root)
    try:
        text = e.section(".text")
        text_size = text["sh_size"]
        syms = e.symbols()
        owner_file = e.line_owner(text_size)
        decl, decl_at = e.declarations()
        labels = _asm_labels(root)

        def symbol_module(name: str, addr: Optional[int] = None) -> str:
            f = decl_at.get(addr) if addr is not None else None
            if f and module_of(f, root):
                return module_of(f, root)
            base = _base_name(name)
            for n in (name, base):
                f = decl.get(n)
                if f and module_of(f, root):
                    return module_of(f, root)
            if base in labels:
                return module_of(labels[base], root) or "?"
            return _library_group(base)

        # .text symbols with a size cover their bytes; zero-size labels (asm) reach to the next symbol
        text_syms = sorted((v, sz, n) for sec, v, sz, n, t in syms if sec == ".text")
        starts = sorted({v for v, sz, n in text_syms})
        cover: List[Optional[tuple]] = [None] * text_size
        for v, sz, n in text_syms:
            if sz:
                for a in range(v, min(v + sz, text_size)):
                    if cover[a] is None:
                        cover[a] = (n, v)
        for v, sz, n in text_syms:
            if not sz and v < text_size and cover[v] is None:
                nxt = next((s for s in starts if s > v), text_size)
                for a in range(v, nxt):
                    if cover[a] is None:
                        cover[a] = (n, v)
                    else:
                        break

        code: Dict[str, int] = defaultdict(int)
        const: Dict[str, int] = defaultdict(int)
        symbols_of: Dict[str, set] = defaultdict(set)
        for a in range(text_size):
            f = owner_file[a]
            m = module_of(f, root) if f else None
            sym = cover[a][0] if cover[a] is not None else None
            if m is None and sym is not None:
                m = symbol_module(sym, cover[a][1])
            if m is None:
                # system-header code inlined into one of ours: the enclosing function's module
                m = _JUMP_TABLES if sym is None and f is None else "?"
            if owner_file[a] is None and (m == _JUMP_TABLES or sym is not None and m != "?" and
                                          not m.startswith(("lib", "avr", "C "))):
                const[m] += 1        # a table or an asm label without line information
            else:
                code[m] += 1
            if sym is not None and m.startswith(("lib", "avr", "C ", "other")):
                symbols_of[m].add(_base_name(sym))

        # .data: its initial values are in flash too (copied to RAM at start-up)
        data = e.section(".data")
        data_size = data["sh_size"] if data is not None else 0
        ram: Dict[str, int] = defaultdict(int)
        data_flash: Dict[str, int] = defaultdict(int)
        ram_syms = [(sec, v, sz, n) for sec, v, sz, n, t in syms if sec in (".data", ".bss", ".noinit") and sz]
        covered = defaultdict(set)
        for sec, v, sz, n in ram_syms:
            m = symbol_module(n, v)
            if m.startswith(("lib", "avr", "C ", "other")):
                m = "?" if not n.startswith("__") else m
            for a in range(v, v + sz):
                if a in covered[sec]:
                    continue
                covered[sec].add(a)
                ram[m] += 1
                if sec == ".data":
                    data_flash[m] += 1
        ram_total = sum(s["sh_size"] for s in e.elf.iter_sections() if s.name in (".data", ".bss", ".noinit"))
        unnamed_ram = ram_total - sum(ram.values())
        if unnamed_ram:
            ram["? (no symbol: padding)"] += unnamed_ram
        unnamed_data = data_size - sum(data_flash.values())
        if unnamed_data:
            data_flash["? (no symbol: padding)"] += unnamed_data

        modules = sorted(set(code) | set(const) | set(ram) | set(data_flash))
        rows = []
        for m in modules:
            c, k, d = code.get(m, 0), const.get(m, 0), data_flash.get(m, 0)
            rows.append({"module": m, "code": c, "const": k, "data_init": d, "flash": c + k + d,
                         "ram": ram.get(m, 0),
                         "symbols": sorted(symbols_of[m]) if m in symbols_of else []})
        rows.sort(key=lambda r: (-r["flash"], r["module"]))
        return {"text": text_size, "data": data_size, "flash_used": text_size + data_size, "ram_used": ram_total,
                "modules": rows}
    finally:
        e.close()


def _copy_tree(dest: Path, root: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy(root / "platformio.ini", dest / "platformio.ini")
    shutil.copytree(root / "firmware", dest / "firmware", ignore=shutil.ignore_patterns(".pio", "bench"))
    return dest


def _sections(elf: Path) -> Dict[str, bytes]:
    with open(elf, "rb") as fh:
        f = ELFFile(fh)
        return {n: f.get_section_by_name(n).data() for n in (".text", ".data") if f.get_section_by_name(n)}


def measure_size(env: str = "uno", root: Path = REPO_ROOT, workdir: Optional[Path] = None) -> dict:
    """Build `env` from root's platformio.ini and firmware/ (a temporary copy), as is and with line
    information; check that both programs are the same bytes; return the per-module table."""
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="bikectl-size-")
        workdir = Path(tmp.name)
    try:
        proj = _copy_tree(Path(workdir) / "tree", root)
        if f"[env:{env}]" not in (proj / "platformio.ini").read_text():
            raise SizeError(f"unknown firmware environment {env!r} (platformio.ini has env:uno and env:uno_hil)")
        (proj / "size_debug_info.py").write_text(_DEBUG_SCRIPT)
        with open(proj / "platformio.ini", "a") as ini:
            ini.write(f"\n[env:{env}_size]\nextends = env:{env}\nextra_scripts = post:size_debug_info.py\n")
        plain = bbuild.build(env, proj)
        dbg = bbuild.build(env + "_size", proj)
        a, b = _sections(plain.elf), _sections(dbg.elf)
        if a != b:
            raise SizeError("the build with line information is not byte-identical to the plain one "
                            f"({', '.join(k for k in a if a.get(k) != b.get(k))} differ): no attribution")
        res = attribute(dbg.elf, proj)
        if res["flash_used"] != plain.flash_used:
            raise SizeError(f"flash by sections {res['flash_used']} B is not PlatformIO's {plain.flash_used} B")
        res.update({"env": env, "flash_max": plain.flash_max, "flash_free": plain.flash_max - plain.flash_used,
                    "ram_max": plain.ram_max, "ram_platformio": plain.ram_used, "identical_to_plain_build": True})
        return res
    finally:
        if tmp is not None:
            tmp.cleanup()


def format_table(res: dict) -> str:
    lines = [f"{res['env']}: flash {res['flash_used']:,} of {res['flash_max']:,} B ({res['flash_free']:,} B free), "
             f"static RAM {res['ram_used']:,} of {res['ram_max']:,} B; by source module (the line table of a "
             f"byte-identical build with line information):",
             "| module | flash B | code | tables / asm | .data init | static RAM B |",
             "|---|---|---|---|---|---|"]
    for r in res["modules"]:
        lines.append(f"| {r['module']} | {r['flash']:,} | {r['code']:,} | {r['const']:,} | {r['data_init']:,} | "
                     f"{r['ram']:,} |")
    lines.append(f"| total | {res['flash_used']:,} | {sum(r['code'] for r in res['modules']):,} | "
                 f"{sum(r['const'] for r in res['modules']):,} | {res['data']:,} | {res['ram_used']:,} |")
    libs = [r for r in res["modules"] if r["symbols"]]
    for r in libs:
        lines.append(f"{r['module']}: {', '.join(r['symbols'])}")
    return "\n".join(lines)
