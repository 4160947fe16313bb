"""Method adapters: the contract (`base`, with the queries of `queries` and the typed parameters of
`params`), discovery (`registry`) and the methods themselves."""
