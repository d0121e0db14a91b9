"""Pure geometry below the estimators and the simulator: multilateration and angles."""
