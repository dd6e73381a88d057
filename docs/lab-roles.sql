-- The lab store's roles, row-level security and append-only guard: what `magbench lab migrate` applies as one step (generated from bench/lab/roles.py; a test keeps it equal).
-- roles (owner, bench, approver, auditor), row-level security by store_uid, append-only for all

DO $$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'magbench_owner') THEN CREATE ROLE magbench_owner NOLOGIN; END IF; END $$;

DO $$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'magbench_bench') THEN CREATE ROLE magbench_bench NOLOGIN; END IF; END $$;

DO $$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'magbench_approver') THEN CREATE ROLE magbench_approver NOLOGIN; END IF; END $$;

DO $$ BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'magbench_auditor') THEN CREATE ROLE magbench_auditor NOLOGIN; END IF; END $$;

ALTER ROLE magbench_owner SET idle_in_transaction_session_timeout = '60s';

ALTER ROLE magbench_bench SET idle_in_transaction_session_timeout = '60s';

ALTER ROLE magbench_approver SET idle_in_transaction_session_timeout = '60s';

ALTER ROLE magbench_auditor SET idle_in_transaction_session_timeout = '60s';

DO $$ BEGIN IF NOT pg_has_role(current_user, 'magbench_owner', 'MEMBER') THEN EXECUTE format('GRANT magbench_owner TO %I', current_user); END IF; END $$;

DO $$ BEGIN EXECUTE format('ALTER DATABASE %I SET idle_in_transaction_session_timeout = %L', current_database(), '60s'); EXECUTE format('REVOKE ALL ON DATABASE %I FROM PUBLIC', current_database()); EXECUTE format('GRANT CONNECT ON DATABASE %I TO magbench_bench, magbench_approver, magbench_auditor', current_database()); EXECUTE format('GRANT TEMPORARY ON DATABASE %I TO magbench_bench', current_database()); END $$;

REVOKE ALL ON SCHEMA public FROM PUBLIC;

GRANT USAGE ON SCHEMA public TO magbench_owner, magbench_bench, magbench_approver, magbench_auditor;

GRANT CREATE ON SCHEMA public TO magbench_owner;

CREATE TABLE bench_logins (
            login name PRIMARY KEY,
            code text NOT NULL UNIQUE CHECK (code ~ '^[A-Z0-9]{1,6}$'),
            created_at timestamptz NOT NULL DEFAULT now(),
            created_by text NOT NULL DEFAULT session_user
        );

CREATE FUNCTION magbench_refuse_change() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'the lab store is append-only: % on % refused', TG_OP, TG_TABLE_NAME
        USING ERRCODE = 'insufficient_privilege';
END $$;

ALTER FUNCTION magbench_refuse_change() OWNER TO magbench_owner;

ALTER TABLE magbench_schema OWNER TO magbench_owner;

REVOKE ALL ON magbench_schema FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON magbench_schema FROM magbench_owner;

CREATE TRIGGER magbench_schema_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON magbench_schema FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE magbench_schema ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON magbench_schema TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY magbench_schema_read ON magbench_schema FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE stations OWNER TO magbench_owner;

REVOKE ALL ON stations FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON stations FROM magbench_owner;

GRANT UPDATE (store_uid) ON stations TO magbench_owner;

CREATE TRIGGER stations_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON stations FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE stations ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON stations TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY stations_read ON stations FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE bench_logins OWNER TO magbench_owner;

REVOKE ALL ON bench_logins FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON bench_logins FROM magbench_owner;

CREATE TRIGGER bench_logins_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON bench_logins FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE bench_logins ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON bench_logins TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY bench_logins_read ON bench_logins FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE runs OWNER TO magbench_owner;

REVOKE ALL ON runs FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON runs FROM magbench_owner;

GRANT UPDATE (store_uid) ON runs TO magbench_owner;

CREATE TRIGGER runs_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON runs FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE runs ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON runs TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY runs_read ON runs FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE chain OWNER TO magbench_owner;

REVOKE ALL ON chain FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON chain FROM magbench_owner;

CREATE TRIGGER chain_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON chain FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE chain ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON chain TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY chain_read ON chain FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE seals OWNER TO magbench_owner;

REVOKE ALL ON seals FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON seals FROM magbench_owner;

CREATE TRIGGER seals_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON seals FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE seals ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON seals TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY seals_read ON seals FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE samples OWNER TO magbench_owner;

REVOKE ALL ON samples FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON samples FROM magbench_owner;

CREATE TRIGGER samples_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON samples FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE samples ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON samples TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY samples_read ON samples FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE events OWNER TO magbench_owner;

REVOKE ALL ON events FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON events FROM magbench_owner;

CREATE TRIGGER events_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON events FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE events ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON events TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY events_read ON events FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE results OWNER TO magbench_owner;

REVOKE ALL ON results FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON results FROM magbench_owner;

CREATE TRIGGER results_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON results FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE results ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON results TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY results_read ON results FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE measurements OWNER TO magbench_owner;

REVOKE ALL ON measurements FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON measurements FROM magbench_owner;

CREATE TRIGGER measurements_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON measurements FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE measurements ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON measurements TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY measurements_read ON measurements FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE audit OWNER TO magbench_owner;

REVOKE ALL ON audit FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON audit FROM magbench_owner;

CREATE TRIGGER audit_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON audit FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE audit ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON audit TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY audit_read ON audit FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE certificates OWNER TO magbench_owner;

REVOKE ALL ON certificates FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON certificates FROM magbench_owner;

GRANT UPDATE (store_uid) ON certificates TO magbench_owner;

CREATE TRIGGER certificates_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON certificates FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE certificates ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON certificates TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY certificates_read ON certificates FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE certificate_files OWNER TO magbench_owner;

REVOKE ALL ON certificate_files FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON certificate_files FROM magbench_owner;

CREATE TRIGGER certificate_files_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON certificate_files FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE certificate_files ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON certificate_files TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY certificate_files_read ON certificate_files FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE certificate_actions OWNER TO magbench_owner;

REVOKE ALL ON certificate_actions FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON certificate_actions FROM magbench_owner;

CREATE TRIGGER certificate_actions_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON certificate_actions FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE certificate_actions ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON certificate_actions TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY certificate_actions_read ON certificate_actions FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE arrivals OWNER TO magbench_owner;

REVOKE ALL ON arrivals FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON arrivals FROM magbench_owner;

GRANT UPDATE (store_uid) ON arrivals TO magbench_owner;

CREATE TRIGGER arrivals_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON arrivals FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE arrivals ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON arrivals TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY arrivals_read ON arrivals FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE heartbeats OWNER TO magbench_owner;

REVOKE ALL ON heartbeats FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON heartbeats FROM magbench_owner;

CREATE TRIGGER heartbeats_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON heartbeats FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE heartbeats ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON heartbeats TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY heartbeats_read ON heartbeats FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE lab_settings OWNER TO magbench_owner;

REVOKE ALL ON lab_settings FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON lab_settings FROM magbench_owner;

CREATE TRIGGER lab_settings_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON lab_settings FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE lab_settings ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON lab_settings TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY lab_settings_read ON lab_settings FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE lab_certificates OWNER TO magbench_owner;

REVOKE ALL ON lab_certificates FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON lab_certificates FROM magbench_owner;

GRANT UPDATE (id) ON lab_certificates TO magbench_owner;

CREATE TRIGGER lab_certificates_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON lab_certificates FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE lab_certificates ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON lab_certificates TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY lab_certificates_read ON lab_certificates FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE lab_certificate_files OWNER TO magbench_owner;

REVOKE ALL ON lab_certificate_files FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON lab_certificate_files FROM magbench_owner;

CREATE TRIGGER lab_certificate_files_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON lab_certificate_files FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE lab_certificate_files ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON lab_certificate_files TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY lab_certificate_files_read ON lab_certificate_files FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE lab_certificate_actions OWNER TO magbench_owner;

REVOKE ALL ON lab_certificate_actions FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON lab_certificate_actions FROM magbench_owner;

CREATE TRIGGER lab_certificate_actions_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON lab_certificate_actions FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE lab_certificate_actions ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON lab_certificate_actions TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY lab_certificate_actions_read ON lab_certificate_actions FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER TABLE lab_audit OWNER TO magbench_owner;

REVOKE ALL ON lab_audit FROM PUBLIC;

REVOKE UPDATE, DELETE, TRUNCATE ON lab_audit FROM magbench_owner;

CREATE TRIGGER lab_audit_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON lab_audit FOR EACH STATEMENT EXECUTE FUNCTION magbench_refuse_change();

ALTER TABLE lab_audit ENABLE ROW LEVEL SECURITY;

GRANT SELECT ON lab_audit TO magbench_bench, magbench_approver, magbench_auditor;

CREATE POLICY lab_audit_read ON lab_audit FOR SELECT TO magbench_bench, magbench_approver, magbench_auditor USING (true);

ALTER SEQUENCE heartbeats_id_seq OWNER TO magbench_owner;

GRANT USAGE ON SEQUENCE heartbeats_id_seq TO magbench_bench;

GRANT INSERT ON stations TO magbench_bench;

CREATE POLICY stations_insert_bench ON stations FOR INSERT TO magbench_bench WITH CHECK (code = (SELECT b.code FROM bench_logins b WHERE b.login = current_user));

GRANT INSERT ON runs TO magbench_bench;

CREATE POLICY runs_insert_bench ON runs FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON chain TO magbench_bench;

CREATE POLICY chain_insert_bench ON chain FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON seals TO magbench_bench;

CREATE POLICY seals_insert_bench ON seals FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON samples TO magbench_bench;

CREATE POLICY samples_insert_bench ON samples FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON events TO magbench_bench;

CREATE POLICY events_insert_bench ON events FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON results TO magbench_bench;

CREATE POLICY results_insert_bench ON results FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON measurements TO magbench_bench;

CREATE POLICY measurements_insert_bench ON measurements FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON audit TO magbench_bench;

CREATE POLICY audit_insert_bench ON audit FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON certificates TO magbench_bench;

CREATE POLICY certificates_insert_bench ON certificates FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON certificate_files TO magbench_bench;

CREATE POLICY certificate_files_insert_bench ON certificate_files FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON certificate_actions TO magbench_bench;

CREATE POLICY certificate_actions_insert_bench ON certificate_actions FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON arrivals TO magbench_bench;

CREATE POLICY arrivals_insert_bench ON arrivals FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON heartbeats TO magbench_bench;

CREATE POLICY heartbeats_insert_bench ON heartbeats FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON certificate_actions TO magbench_approver;

CREATE POLICY certificate_actions_insert_approver ON certificate_actions FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT INSERT ON certificate_files TO magbench_approver;

CREATE POLICY certificate_files_insert_approver ON certificate_files FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT INSERT ON lab_settings TO magbench_bench;

CREATE POLICY lab_settings_insert_bench ON lab_settings FOR INSERT TO magbench_bench WITH CHECK (true);

GRANT INSERT ON lab_settings TO magbench_approver;

CREATE POLICY lab_settings_insert_approver ON lab_settings FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT INSERT ON lab_certificates TO magbench_bench;

CREATE POLICY lab_certificates_insert_bench ON lab_certificates FOR INSERT TO magbench_bench WITH CHECK (store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON lab_certificates TO magbench_approver;

CREATE POLICY lab_certificates_insert_approver ON lab_certificates FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT INSERT ON lab_certificate_files TO magbench_bench;

CREATE POLICY lab_certificate_files_insert_bench ON lab_certificate_files FOR INSERT TO magbench_bench WITH CHECK (true);

GRANT INSERT ON lab_certificate_files TO magbench_approver;

CREATE POLICY lab_certificate_files_insert_approver ON lab_certificate_files FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT INSERT ON lab_certificate_actions TO magbench_bench;

CREATE POLICY lab_certificate_actions_insert_bench ON lab_certificate_actions FOR INSERT TO magbench_bench WITH CHECK (true);

GRANT INSERT ON lab_certificate_actions TO magbench_approver;

CREATE POLICY lab_certificate_actions_insert_approver ON lab_certificate_actions FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT INSERT ON lab_audit TO magbench_bench;

CREATE POLICY lab_audit_insert_bench ON lab_audit FOR INSERT TO magbench_bench WITH CHECK (store_uid IS NULL OR store_uid = (SELECT s.store_uid FROM stations s JOIN bench_logins b ON b.code = s.code WHERE b.login = current_user));

GRANT INSERT ON lab_audit TO magbench_approver;

CREATE POLICY lab_audit_insert_approver ON lab_audit FOR INSERT TO magbench_approver WITH CHECK (true);

GRANT USAGE ON SEQUENCE lab_certificates_id_seq TO magbench_bench, magbench_approver;

GRANT USAGE ON SEQUENCE lab_certificate_files_id_seq TO magbench_bench, magbench_approver;

GRANT USAGE ON SEQUENCE lab_certificate_actions_id_seq TO magbench_bench, magbench_approver;

GRANT USAGE ON SEQUENCE lab_audit_id_seq TO magbench_bench, magbench_approver;

-- magbench lab add-bench B2 (the verifier made from a generated password, which goes into a 0600 pgpass file):
-- CREATE ROLE magbench_bench_b2 LOGIN IN ROLE magbench_bench PASSWORD 'SCRAM-SHA-256$4096:…';
-- ALTER ROLE magbench_bench_b2 SET idle_in_transaction_session_timeout = '60s';
-- INSERT INTO bench_logins (login, code) VALUES ('magbench_bench_b2', 'B2');
-- add-approver / add-auditor: the same CREATE and ALTER ROLE, in magbench_approver / magbench_auditor.
