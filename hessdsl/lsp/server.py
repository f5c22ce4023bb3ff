"""`hess lsp`: the .hess language server (pygls, stdio).

Protocol glue only: documents go into the `Workspace` of hessdsl/lsp/analysis.py, whose
answers are converted to lsprotocol types here. A change is checked after a short pause in
typing (DEBOUNCE_S), in a worker thread so that hover and completion stay answered; the
documents that depend on the changed file (a study using an edited pack) are checked again
with it, and diagnostics are published for every file they point into.
"""

from __future__ import annotations

import asyncio
import logging
import traceback
from pathlib import Path

from lsprotocol import types
from pygls.lsp.server import LanguageServer
from pygls.uris import from_fs_path, to_fs_path

from hessdsl import __version__
from hessdsl.diagnostics import Diagnostic, HessError, Span
from hessdsl.lang.format import format_text
from hessdsl.lsp import analysis as an
from hessdsl.lsp import lookup, outline
from hessdsl.lsp.completion import complete

DEBOUNCE_S = 0.05
"""Pause after the last change before checking; a check of a study takes ~0.1 s."""

SYMBOL_KINDS = {
    "model": types.SymbolKind.Class, "record": types.SymbolKind.Struct,
    "connector": types.SymbolKind.Interface, "package": types.SymbolKind.Package,
    "study": types.SymbolKind.Module, "type": types.SymbolKind.TypeParameter,
    "component": types.SymbolKind.Field, "parameter": types.SymbolKind.Property,
    "constant": types.SymbolKind.Constant, "variable": types.SymbolKind.Variable,
    "equations": types.SymbolKind.Namespace, "sweep": types.SymbolKind.Array,
}
COMPLETION_KINDS = {
    "class": types.CompletionItemKind.Class, "package": types.CompletionItemKind.Module,
    "component": types.CompletionItemKind.Field, "parameter": types.CompletionItemKind.Property,
    "constant": types.CompletionItemKind.Constant,
    "variable": types.CompletionItemKind.Variable,
    "function": types.CompletionItemKind.Function, "unit": types.CompletionItemKind.Unit,
    "attribute": types.CompletionItemKind.Property,
}

log = logging.getLogger(__name__)


class HessLanguageServer(LanguageServer):
    def __init__(self, lib_paths=()):
        super().__init__("hess", __version__)
        self.hess = an.Workspace(lib_paths)
        self._pending: dict[str, asyncio.Task] = {}
        self._published: dict[str, dict[str, list[Diagnostic]]] = {}  # file -> source -> diags
        self._lock = asyncio.Lock()

    # -- checking ----------------------------------------------------------------------------
    def schedule(self, path: str, delay: float = DEBOUNCE_S) -> None:
        task = self._pending.pop(path, None)
        if task is not None:
            task.cancel()
        self._pending[path] = asyncio.get_running_loop().create_task(self._check(path, delay))

    async def _check(self, path: str, delay: float) -> None:
        await asyncio.sleep(delay)
        async with self._lock:  # one check at a time: they share the parse cache
            for p in [path, *self.hess.dependents(path)]:
                if p not in self.hess.buffers:
                    continue
                try:
                    result = await asyncio.to_thread(self.hess.analyse, p)
                except Exception:  # noqa: BLE001 - a bug: tell the user, keep the server up
                    self.window_log_message(types.LogMessageParams(
                        type=types.MessageType.Error,
                        message=f"hess: internal error while checking {p} (a bug; please "
                                f"report it)\n{traceback.format_exc()}"))
                    continue
                self._publish(result)

    def forget(self, path: str) -> None:
        """A closed document: its diagnostics (in it and in the files it read) go."""
        self.hess.buffers.pop(path, None)
        self.hess.analyses.pop(path, None)
        self._publish(an.Analysis(path, "", [], set(), None), keep=False)

    def _publish(self, result: an.Analysis, keep: bool = True) -> None:
        by_file: dict[str, list[Diagnostic]] = {result.path: []} if keep else {}
        for d in result.diagnostics:
            target = d.span.path if _is_file(d.span.path) else result.path
            if target != d.span.path:  # not in a file (a class name): shown at the top
                d = Diagnostic(Span(result.path), f"{d.span}: {d.message}", d.hints, d.severity)
            by_file.setdefault(str(Path(target).resolve()), []).append(d)
        stale = [f for f, sources in self._published.items() if result.path in sources]
        for f in stale:
            self._published[f].pop(result.path, None)
        for f, diags in by_file.items():
            self._published.setdefault(f, {})[result.path] = diags
        for f in set(stale) | set(by_file) | ({result.path} if not keep else set()):
            merged = list(dict.fromkeys(
                d for diags in self._published.get(f, {}).values() for d in diags))
            self.text_document_publish_diagnostics(types.PublishDiagnosticsParams(
                uri=from_fs_path(f), diagnostics=[lsp_diagnostic(d) for d in merged]))


def _is_file(path: str) -> bool:
    return bool(path) and Path(path).is_file()


def _path(uri: str) -> str:
    return str(Path(to_fs_path(uri)).resolve())


def _range(span: Span) -> types.Range:
    """A span (1-based, end exclusive) as an LSP range; a point span covers one character,
    as the caret of `hess check` does."""
    if span.line <= 0:
        return types.Range(start=types.Position(line=0, character=0),
                           end=types.Position(line=0, character=0))
    start = types.Position(line=span.line - 1, character=max(span.column - 1, 0))
    if span.end_line > 0 and (span.end_line, span.end_column) > (span.line, span.column):
        end = types.Position(line=span.end_line - 1, character=max(span.end_column - 1, 0))
    else:
        end = types.Position(line=start.line, character=start.character + 1)
    return types.Range(start=start, end=end)


def _pos(position: types.Position) -> an.Pos:
    return position.line + 1, position.character + 1


def lsp_diagnostic(d: Diagnostic) -> types.Diagnostic:
    """The message `hess check` prints, with its hints, at the same range; its notes (the
    declaration a value breaks, the inherited equation it clashes with, the CSV header a
    column is missing from) as related places the editor links to."""
    message = "\n".join([d.message, *(f"hint: {h}" for h in d.hints)])
    severity = types.DiagnosticSeverity.Warning if d.severity == "warning" else \
        types.DiagnosticSeverity.Error
    related = [types.DiagnosticRelatedInformation(
        location=types.Location(uri=from_fs_path(str(Path(n.span.path).resolve())),
                                range=_range(n.span)), message=n.message)
        for n in d.notes if n.span.path]
    return types.Diagnostic(range=_range(d.span), message=message, severity=severity,
                            source="hess", related_information=related or None)


def _symbol(s: an.Symbol) -> types.DocumentSymbol:
    return types.DocumentSymbol(
        name=s.name, kind=SYMBOL_KINDS.get(s.kind, types.SymbolKind.Object),
        range=_range(s.span), selection_range=_range(s.name_span), detail=s.detail or None,
        children=[_symbol(c) for c in s.children])


def build(lib_paths=()) -> HessLanguageServer:
    server = HessLanguageServer(lib_paths)

    @server.feature(types.TEXT_DOCUMENT_DID_OPEN)
    async def did_open(ls: HessLanguageServer, params: types.DidOpenTextDocumentParams):
        path = _path(params.text_document.uri)
        ls.hess.buffers[path] = params.text_document.text
        ls.schedule(path, 0)

    @server.feature(types.TEXT_DOCUMENT_DID_CHANGE)
    async def did_change(ls: HessLanguageServer, params: types.DidChangeTextDocumentParams):
        path = _path(params.text_document.uri)
        ls.hess.buffers[path] = ls.workspace.get_text_document(params.text_document.uri).source
        ls.schedule(path)

    @server.feature(types.TEXT_DOCUMENT_DID_SAVE)
    async def did_save(ls: HessLanguageServer, params: types.DidSaveTextDocumentParams):
        ls.schedule(_path(params.text_document.uri), 0)

    @server.feature(types.TEXT_DOCUMENT_DID_CLOSE)
    async def did_close(ls: HessLanguageServer, params: types.DidCloseTextDocumentParams):
        path = _path(params.text_document.uri)
        dependents = ls.hess.dependents(path)
        ls.forget(path)
        for dependent in dependents:  # they read the file from disk again
            ls.schedule(dependent, 0)

    def analysed(ls: HessLanguageServer, uri: str) -> an.Analysis | None:
        path = _path(uri)
        result = ls.hess.analyses.get(path)
        if result is not None and path in ls.hess.buffers:  # answers on the text as typed
            result = an.Analysis(result.path, ls.hess.buffers[path], result.diagnostics,
                                 result.depends_on, result.model)
        return result

    @server.feature(types.TEXT_DOCUMENT_HOVER)
    def hover(ls: HessLanguageServer, params: types.HoverParams):
        result = analysed(ls, params.text_document.uri)
        others = [a for p, a in ls.hess.analyses.items() if result and p != result.path]
        found = lookup.hover(result, _pos(params.position), others) if result else None
        if found is None:
            return None
        return types.Hover(contents=types.MarkupContent(kind=types.MarkupKind.Markdown,
                                                        value=found.markdown),
                           range=_range(found.span))

    @server.feature(types.TEXT_DOCUMENT_DEFINITION)
    def definition(ls: HessLanguageServer, params: types.DefinitionParams):
        result = analysed(ls, params.text_document.uri)
        found = lookup.definition(result, _pos(params.position)) if result else None
        if found is None:
            return None
        return types.Location(uri=from_fs_path(str(Path(found.path).resolve())),
                              range=_range(found.span))

    @server.feature(types.TEXT_DOCUMENT_COMPLETION,
                    types.CompletionOptions(trigger_characters=[".", "["]))
    def completion(ls: HessLanguageServer, params: types.CompletionParams):
        result = analysed(ls, params.text_document.uri)
        items = complete(result, _pos(params.position)) if result else []
        return types.CompletionList(is_incomplete=False, items=[
            types.CompletionItem(label=c.label, detail=c.detail or None,
                                 kind=COMPLETION_KINDS.get(c.kind)) for c in items])

    @server.feature(types.TEXT_DOCUMENT_DOCUMENT_SYMBOL)
    def document_symbol(ls: HessLanguageServer, params: types.DocumentSymbolParams):
        result = analysed(ls, params.text_document.uri)
        return [_symbol(s) for s in outline.symbols(result)] if result else []

    @server.feature(types.TEXT_DOCUMENT_CODE_ACTION,
                    types.CodeActionOptions(code_action_kinds=[types.CodeActionKind.QuickFix]))
    def code_action(ls: HessLanguageServer, params: types.CodeActionParams):
        result = analysed(ls, params.text_document.uri)
        if result is None:
            return []
        r = params.range
        span = Span(result.path, r.start.line + 1, r.start.character + 1, r.end.line + 1,
                    r.end.character + 1)
        return [types.CodeAction(
            title=f.title, kind=types.CodeActionKind.QuickFix,
            diagnostics=[lsp_diagnostic(f.diagnostic)],
            edit=types.WorkspaceEdit(changes={params.text_document.uri: [
                types.TextEdit(range=_range(f.span), new_text=f.new_text)]}))
            for f in outline.fixes(result, span)]

    @server.feature(types.TEXT_DOCUMENT_FORMATTING)
    def formatting(ls: HessLanguageServer, params: types.DocumentFormattingParams):
        doc = ls.workspace.get_text_document(params.text_document.uri)
        try:
            formatted = format_text(doc.source, _path(params.text_document.uri))
        except HessError:
            return None  # syntax errors: the diagnostics say where
        if formatted == doc.source:
            return []
        end = types.Position(line=len(doc.lines), character=0)
        return [types.TextEdit(range=types.Range(start=types.Position(line=0, character=0),
                                                 end=end), new_text=formatted)]

    return server


def serve(lib_paths=()) -> int:
    build(lib_paths).start_io()
    return 0
