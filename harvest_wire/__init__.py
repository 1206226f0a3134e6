"""harvest_wire: the models that cross the wire between the service and its clients, pydantic
and the standard library only, so that `harvest_client` needs neither the server nor torch.

`scenario` (a scenario as written), `report` (the report as sent and stored), `specs` (the
gate's and the radius's), `policy` (a policy's manifest), `schemas` (the request, the job
views, pages, probes) and `problems` (RFC 9457 problem details). It imports no other harvest
package."""
