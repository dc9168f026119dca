"""Compliant insertion control after the seed's section 4: observer, admittance, CLIK, search."""
