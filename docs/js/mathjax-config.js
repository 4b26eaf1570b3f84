// MathJax settings for the $...$ / $$...$$ formulas of the pages (pymdownx.arithmatex, generic mode, wraps them
// in \( \) and \[ \] inside elements of class "arithmatex"). Typeset again after every instant page change.
window.MathJax = {
  tex: { inlineMath: [["\\(", "\\)"]], displayMath: [["\\[", "\\]"]], processEscapes: true },
  options: { ignoreHtmlClass: ".*", processHtmlClass: "arithmatex" },
};
if (typeof document$ !== "undefined") {
  document$.subscribe(() => {
    if (window.MathJax && MathJax.typesetPromise) {
      MathJax.typesetClear();
      MathJax.typesetPromise();
    }
  });
}
