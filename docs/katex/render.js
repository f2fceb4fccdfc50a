// Renders the math that pymdownx.arithmatex leaves in .arithmatex elements (\( \) inline, \[ \]
// display) with the KaTeX beside this file, so the site needs no network: KaTeX 0.19.1 from npm's
// katex package, its dist/ files katex.min.js, katex.min.css, contrib/auto-render.min.js and the
// woff2 fonts (LICENSE: KaTeX's). Material's document$ runs it on each page it shows.
document$.subscribe(({ body }) => {
  for (const element of body.querySelectorAll(".arithmatex")) {
    renderMathInElement(element, {
      delimiters: [
        { left: "\\(", right: "\\)", display: false },
        { left: "\\[", right: "\\]", display: true },
      ],
    });
  }
});
