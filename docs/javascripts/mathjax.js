// MathJax 3 configuration for pymdownx.arithmatex (generic mode): typeset only the
// elements arithmatex marks, with its \( \) and \[ \] delimiters. The MathJax bundle
// itself is served from this site (javascripts/mathjax/, added by scripts/docs_hooks.py).
window.MathJax = {
  tex: {
    inlineMath: [["\\(", "\\)"]],
    displayMath: [["\\[", "\\]"]],
    processEscapes: true,
    processEnvironments: true,
    // An undefined macro is an error (mjx-merror), not red text, so that the docs check
    // (scripts/docs_check.py) catches a typo in an equation.
    packages: { "[-]": ["noundefined"] },
  },
  options: {
    ignoreHtmlClass: ".*|",
    processHtmlClass: "arithmatex",
  },
};
