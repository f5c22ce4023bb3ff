"""`hess lsp` end to end: a real client (pytest-lsp) talks to the server over stdio, against
the shipped library and a broken copy of it. Diagnostics are `hess check`'s; hover, definition,
completion, the outline and quick fixes answer from the checked models; the latency budgets of
docs/editors.md hold on a warm server (diagnostics of a 200-line study ≤ 300 ms after a change,
hover, definition and completion ≤ 100 ms)."""

from __future__ import annotations

import asyncio
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

import pytest
import pytest_lsp
from lsprotocol import types
from pytest_lsp import ClientServerConfig, LanguageClient

from hessdsl.compile.check import check_file
from hessdsl.lsp.server import lsp_diagnostic

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
BIG = REPO / "tests" / "data" / "editor" / "big" / "big_study.hess"

pytestmark = pytest.mark.asyncio(loop_scope="module")


@pytest_lsp.fixture(scope="module", config=ClientServerConfig(
    server_command=[sys.executable, "-m", "hessdsl.cli", "lsp"], server_env=dict(os.environ)))
async def client(lsp_client: LanguageClient):
    await lsp_client.initialize_session(types.InitializeParams(
        capabilities=pytest_lsp.client_capabilities("visual-studio-code"),
        root_uri=MODELS.as_uri()))
    yield
    await lsp_client.shutdown_session()


@pytest.fixture(scope="module")
def broken_copy(tmp_path_factory) -> Path:
    """A copy of the library whose files the tests break."""
    root = tmp_path_factory.mktemp("lib") / "models"
    shutil.copytree(MODELS, root)
    return root


async def published(client: LanguageClient, uri: str, action=None, timeout: float = 60):
    """The diagnostics the server publishes for ``uri`` after ``action`` (and the seconds it
    took)."""
    client.diagnostics.pop(uri, None)
    t0 = time.perf_counter()
    if action is not None:
        action()
    while uri not in client.diagnostics:
        if time.perf_counter() - t0 > timeout:
            raise AssertionError(f"no diagnostics for {uri}")
        await asyncio.sleep(0.002)
    return list(client.diagnostics[uri]), time.perf_counter() - t0


def open_doc(client: LanguageClient, path: Path, text: str | None = None):
    client.text_document_did_open(types.DidOpenTextDocumentParams(types.TextDocumentItem(
        uri=path.as_uri(), language_id="hess", version=1,
        text=path.read_text(encoding="utf-8") if text is None else text)))


def change_doc(client: LanguageClient, path: Path, text: str, version: int):
    client.text_document_did_change(types.DidChangeTextDocumentParams(
        text_document=types.VersionedTextDocumentIdentifier(uri=path.as_uri(), version=version),
        content_changes=[types.TextDocumentContentChangeWholeDocument(text=text)]))


def at(path: Path, line: int, column: int) -> dict:
    """Request parameters for a 1-based line and column."""
    return {"text_document": types.TextDocumentIdentifier(uri=path.as_uri()),
            "position": types.Position(line=line - 1, character=column - 1)}


def where(path: Path, needle: str, offset: int = 0) -> tuple[int, int]:
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if needle in line:
            return n, line.index(needle) + 1 + offset
    raise AssertionError(needle)


PAPER = MODELS / "paper_study.hess"


async def test_the_shipped_study_has_no_diagnostics(client):
    diagnostics, _ = await published(client, PAPER.as_uri(), lambda: open_doc(client, PAPER))
    assert diagnostics == []


async def test_a_cycle_column_the_file_lacks_is_shown_at_the_users_line(client):
    """The server reads the study's cycle as `hess run` will: the misspelt column name is
    marked where the unsaved buffer sets it, with the CSV header as its related place (the
    note `hess check` prints under it)."""
    text = PAPER.read_text(encoding="utf-8").replace(
        "cycle(repeat = 5)", 'cycle(repeat = 5, speed_column = "cycMpz")')
    target = PAPER.parent / "cycle_probe.hess"  # never written: the editor's unsaved buffer
    (found,), _ = await published(client, target.as_uri(), lambda: open_doc(client, target,
                                                                            text))
    line, column = next((n, ln.index('"cycMpz"') + 1)
                        for n, ln in enumerate(text.splitlines(), 1) if "cycMpz" in ln)
    assert "column 'cycMpz' (speed) not found in the header" in found.message
    assert (found.range.start.line + 1, found.range.start.character + 1) == (line, column)
    (related,) = found.related_information
    assert related.location.uri.endswith("wltc_3b.csv") and related.location.range.start.line == 0
    client.text_document_did_close(types.DidCloseTextDocumentParams(
        types.TextDocumentIdentifier(uri=target.as_uri())))


async def test_hover_a_parameter_shows_its_value_in_the_declared_unit(client):
    found = await client.text_document_hover_async(types.HoverParams(
        **at(PAPER, *where(PAPER, "E_tot = 60"))))
    text = found.contents.value
    assert "**parameter** `hess.E_tot`: `Energy` [J]" in text
    assert "total design energy of both packs" in text
    assert "= 2.16e+08 J (60 kW·h) at hess.gamma = 0.5" in text
    assert "TwoPacks.hess:" in text


async def test_hover_in_a_model_shows_the_value_there_and_in_the_open_study(client):
    topo = MODELS / "HESS" / "Topologies" / "TwoPacks.hess"
    await published(client, topo.as_uri(), lambda: open_doc(client, topo))
    found = await client.text_document_hover_async(types.HoverParams(
        **at(topo, *where(topo, "hp(E = gamma*E_tot", 3))))
    text = found.contents.value
    assert text.startswith("**parameter** `hp.E`: `Energy` [J]")
    assert "\n\n= 1.08e+08 J (30 kW·h)\n\n" in text  # gamma*E_tot with the defaults
    assert text.endswith("in `PaperStudy` (`hess.hp.E`): = 1.08e+08 J (30 kW·h) at "
                         "hess.gamma = 0.5")


async def test_hover_a_component_and_a_class(client):
    hp = (await client.text_document_hover_async(types.HoverParams(
        **at(PAPER, *where(PAPER, "hess.hp.cell", 6))))).contents.value
    assert hp.startswith("**component** `hess.hp`: model `HESS.Packs.Pack`")
    cell = (await client.text_document_hover_async(types.HoverParams(
        **at(PAPER, *where(PAPER, "hess.hp.cell", 9))))).contents.value
    assert "one of `HESS.Cells.NMC_VTC4`, `HESS.Cells.LFP_ANR26650M1B`, " in cell
    cls = (await client.text_document_hover_async(types.HoverParams(
        **at(PAPER, *where(PAPER, "Cells.NCA_M35A", 7))))).contents.value
    assert cls.startswith("**model** `HESS.Cells.NCA_M35A`")
    assert "NCA_M35A.hess:" in cls


async def test_definition_of_classes_components_and_imports(client):
    async def goto(needle, offset=0):
        loc = await client.text_document_definition_async(types.DefinitionParams(
            **at(PAPER, *where(PAPER, needle, offset))))
        return Path(loc.uri.removeprefix("file://")).name, \
            loc.range.start.line + 1

    topo = MODELS / "HESS" / "Topologies" / "SemiActiveHESS.hess"
    assert await goto("SemiActiveHESS") == (topo.name, where(topo, "model SemiActiveHESS")[0])
    assert await goto("car.motor", 4) == ("Vehicle.hess", where(
        MODELS / "HESS" / "Vehicles" / "Vehicle.hess", "Motor motor")[0])
    assert await goto("car.motor") == ("paper_study.hess", where(PAPER, " car ")[0])
    assert (await goto("HESS.*"))[0] == "package.hess"
    assert await goto("NMC_VTC4") == ("NMC_VTC4.hess", where(
        MODELS / "HESS" / "Cells" / "NMC_VTC4.hess", "model NMC_VTC4")[0])


async def test_completion_of_members_classes_and_units(client):
    text = PAPER.read_text(encoding="utf-8")
    probe = text.replace("  objective energy;", "  sweep hess.hp.\n  objective energy;")
    target = PAPER.parent / "probe.hess"  # never written: the editor's unsaved buffer
    open_doc(client, target, text)
    await published(client, target.as_uri())
    change_doc(client, target, probe, 2)  # typing: the text does not parse now
    await published(client, target.as_uri())

    async def labels(line_text: str, column: int | None = None):
        line = probe.splitlines().index(line_text) + 1
        items = await client.text_document_completion_async(types.CompletionParams(
            **at(target, line, (column or len(line_text)) + 1)))
        return {i.label: i for i in items.items}

    members = await labels("  sweep hess.hp.")
    assert {"cell", "E", "Ns", "Np", "V_design"} <= set(members)
    assert members["cell"].kind == types.CompletionItemKind.Field
    assert members["E"].kind == types.CompletionItemKind.Property
    hess_line = next(ln for ln in probe.splitlines() if "E_tot = 60" in ln)
    in_modifier = await labels(hess_line, hess_line.index("E_tot"))
    assert {"he", "hp", "E_tot", "gamma"} <= set(in_modifier)
    cells = await labels(hess_line, hess_line.index("NCA_M35A"))
    assert {"NCA_M35A", "NMC_VTC4", "GenericCell"} <= set(cells)
    change_doc(client, target, probe.replace("  sweep hess.hp.\n", "  parameter Real q = 1 [kW\n"),
               3)
    await published(client, target.as_uri())
    probe = probe.replace("  sweep hess.hp.\n", "  parameter Real q = 1 [kW\n")
    assert {"kW*h", "V", "Ohm"} <= set(await labels("  parameter Real q = 1 [kW"))
    change_doc(client, target, probe.replace("[kW\n", "[kW\n  Real ;\n"), 4)
    diagnostics, _ = await published(client, target.as_uri())
    assert diagnostics  # a syntax error now …
    diagnostics, _ = await published(client, target.as_uri(), lambda: (
        client.text_document_did_close(types.DidCloseTextDocumentParams(
            types.TextDocumentIdentifier(uri=target.as_uri())))))
    assert diagnostics == []  # … and none once the buffer is closed


async def test_document_symbols_outline_a_model(client):
    pack = MODELS / "HESS" / "Packs" / "Pack.hess"
    open_doc(client, pack)
    await published(client, pack.as_uri())
    (cls,) = await client.text_document_document_symbol_async(types.DocumentSymbolParams(
        text_document=types.TextDocumentIdentifier(uri=pack.as_uri())))
    assert (cls.name, cls.kind) == ("Pack", types.SymbolKind.Class)
    kinds = {c.name: c.kind for c in cls.children}
    assert kinds["cell"] == types.SymbolKind.Field
    assert kinds["Np"] == types.SymbolKind.Property
    assert kinds["R"] == types.SymbolKind.Variable
    assert kinds["equation"] == types.SymbolKind.Namespace


async def test_a_broken_copy_gets_the_diagnostics_of_hess_check_and_quick_fixes(
        client, broken_copy):
    study = broken_copy / "paper_study.hess"
    text = study.read_text(encoding="utf-8").replace("Model3Glider car", "Model3Glidr car")
    text = text.replace("Cycles.WLTC3b cycle", "Cycles.WLTC3b cycel;\n  Real x = ;\n  Real y")
    study.write_text(text, encoding="utf-8")
    diagnostics, _ = await published(client, study.as_uri(), lambda: open_doc(client, study))
    # a syntax error first: every one of them, located
    assert [d.range.start.line for d in diagnostics] == [where(study, "Real x")[0] - 1]
    fixed = text.replace("  Real x = ;\n", "")
    diagnostics, _ = await published(client, study.as_uri(),
                                     lambda: change_doc(client, study, fixed, 2))
    study.write_text(fixed, encoding="utf-8")
    _, problems, _ = check_file(str(study))
    assert diagnostics == [lsp_diagnostic(d) for d in problems]
    assert "'Vehicles' has no class 'Model3Glidr'" in diagnostics[0].message
    assert "hint: did you mean 'Model3Glider'?" in diagnostics[0].message
    actions = await client.text_document_code_action_async(types.CodeActionParams(
        text_document=types.TextDocumentIdentifier(uri=study.as_uri()),
        range=diagnostics[0].range, context=types.CodeActionContext(diagnostics=diagnostics)))
    (fix,) = [a for a in actions if "Model3Glider" in a.title]
    (edit,) = fix.edit.changes[study.as_uri()]
    line = fixed.splitlines()[edit.range.start.line]
    assert line[edit.range.start.character:edit.range.end.character] == "Model3Glidr"
    assert edit.new_text == "Model3Glider"


async def test_an_edit_to_a_library_file_rechecks_the_study_that_uses_it(client, broken_copy):
    study = broken_copy / "paper_study.hess"
    study.write_text(PAPER.read_text(encoding="utf-8"), encoding="utf-8")
    diagnostics, _ = await published(
        client, study.as_uri(), lambda: change_doc(client, study, study.read_text(), 3))
    assert diagnostics == []
    pack = broken_copy / "HESS" / "Packs" / "Pack.hess"
    text = pack.read_text(encoding="utf-8")
    open_doc(client, pack)
    await published(client, pack.as_uri())
    broken = text.replace("P = V*I;", "P = V*I*Np_typo;")

    def edit():
        change_doc(client, pack, broken, 2)

    diagnostics, _ = await published(client, pack.as_uri(), edit)
    while not any("Np_typo" in d.message for d in diagnostics):  # the study's check too
        diagnostics, _ = await published(client, pack.as_uri())
    assert all(d.range.start.line == where(pack, "P = V*I;")[0] - 1 for d in diagnostics)
    diagnostics, _ = await published(client, pack.as_uri(),
                                     lambda: change_doc(client, pack, text, 3))
    while diagnostics:
        diagnostics, _ = await published(client, pack.as_uri())


async def test_latency_on_a_warm_server(client):
    """Diagnostics of a 200-line study ≤ 300 ms after a change; hover, definition and
    completion ≤ 100 ms (medians of several requests, printed; held here with a margin)."""
    text = BIG.read_text(encoding="utf-8")
    assert len(text.splitlines()) == 200
    await published(client, BIG.as_uri(), lambda: open_doc(client, BIG))
    delays = []
    for version in range(2, 9):
        edited = text.replace("times 1\"", f"times 1 (edit {version})\"")
        diagnostics, seconds = await published(
            client, BIG.as_uri(), lambda e=edited, v=version: change_doc(client, BIG, e, v))
        assert diagnostics == []
        delays.append(seconds)
    broken = text.replace("hess.hp.E/hess.E_tot*7 ", "hess.hp.EE/hess.E_tot*7 ")
    diagnostics, seconds = await published(client, BIG.as_uri(),
                                           lambda: change_doc(client, BIG, broken, 20))
    assert "unknown name 'hess.hp.EE'" in diagnostics[0].message
    delays.append(seconds)
    change_doc(client, BIG, text, 21)
    requests = {"hover": [], "definition": [], "completion": []}
    line, column = where(BIG, "hess.hp.E/", 8)
    for _ in range(7):
        for name, call in (
                ("hover", lambda: client.text_document_hover_async(types.HoverParams(
                    **at(BIG, line, column)))),
                ("definition", lambda: client.text_document_definition_async(
                    types.DefinitionParams(**at(BIG, line, column)))),
                ("completion", lambda: client.text_document_completion_async(
                    types.CompletionParams(**at(BIG, line, column - 1))))):
            t0 = time.perf_counter()
            assert await call()
            requests[name].append(time.perf_counter() - t0)
    report = {"diagnostics": delays, **requests}
    print("\nlatency (median / max, ms):", {k: (round(statistics.median(v) * 1e3),
                                               round(max(v) * 1e3)) for k, v in report.items()})
    # the budgets (300 ms / 100 ms) are measured on an idle machine (docs/editors.md); a test
    # shares the cores with the rest of the suite, so it holds them with a margin of 3x
    assert statistics.median(delays) <= 3 * 0.300
    for name in requests:
        assert statistics.median(requests[name]) <= 3 * 0.100, name
