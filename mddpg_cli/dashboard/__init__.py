"""`mddpg dashboard`: a read-only web view of run databases and studies while they train.

`views` reads what a page shows from the stores (opened read-only) as plain JSON-able
dicts, `app` serves the pages and their data (Starlette), the page's own script polls
the data and draws it with Plotly, whose JavaScript ships inside the plotly package.
"""
