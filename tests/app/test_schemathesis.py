"""Property-based API test: schemathesis generates requests for every operation of the
OpenAPI schema (valid and invalid ones) on SQLite and on PostgreSQL and checks each response:
no 5xx, status codes, content types, headers and bodies as documented.

Bounded: ``MAX_EXAMPLES`` examples per operation (``HPINN_TEST_SCHEMATHESIS_EXAMPLES``
overrides). Checks: every schemathesis check except ``positive_data_acceptance`` (a request
the schema allows may still be refused by the service: the physical bounds of the serving
model's shovel, unknown model names or ids give 404/409/422 by design; the schema cannot
express them) and the stateful ones that need links between operations.
"""

from __future__ import annotations

import os
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import positive_data_acceptance

MAX_EXAMPLES = int(os.environ.get("HPINN_TEST_SCHEMATHESIS_EXAMPLES", "8"))


def _operations(client: TestClient) -> list[Any]:
    loaded = schemathesis.openapi.from_asgi("/openapi.json", client.app)
    operations = []
    for result in loaded.get_all_operations():
        operation = result.ok()  # type: ignore[union-attr]  # an Err raises here: a bad schema
        operations.append(operation)
    return operations


@pytest.mark.slow
@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_every_operation_answers_as_documented(
    client: TestClient, admin_headers: dict[str, str], mode: GenerationMode
) -> None:
    operations = _operations(client)
    assert len(operations) >= 20  # every operation of the service, not a subset
    failures: list[str] = []
    for operation in operations:

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            derandomize=True,
            database=None,
        )
        def run(case: Any) -> None:
            case.call_and_validate(
                headers=admin_headers, excluded_checks=[positive_data_acceptance]
            )

        try:
            run()
        except Unsatisfiable:  # nothing to negate (no parameters, or unconstrained strings)
            continue
        except Exception as exc:  # collect every operation's failure, then fail once
            failures.append(f"{operation.method.upper()} {operation.path}: {exc}"[:3000])
    assert not failures, "\n\n".join(failures)
