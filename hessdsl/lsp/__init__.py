"""The .hess language server: `hess lsp` (docs/editors.md)."""
