"""The paper's experiments (§6): studies that vary one parameter, run every method over seeds on
the evaluation split, and write CSV results, Mann-Whitney U p-values and matplotlib figures.
`dorl experiment NAME [--quick]` is the command; `studies.STUDIES` lists what NAME can be,
`runner` runs one, `results` summarises and tests it, `figures` draws it."""
